"""Write LeRobot v3.0 datasets, one episode at a time, safe against a kill: ``convitac record``.

The layout is LeRobot's (the reader beside this module, :mod:`convitac.data.formats.lerobot`,
documents it): ``data/chunk-000/file-000.parquet`` (one row per frame of the primary camera:
``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``), one mp4 per
camera key and episode under ``videos/<key>/chunk-000/file-NNN.mp4``, ``meta/info.json``,
``meta/tasks.parquet``, ``meta/episodes/chunk-000/file-000.parquet`` (per episode: its length,
task, data rows, each video's file and time span, and its statistics) and ``meta/stats.json``.
The keys are named as LeRobot names cameras, ``observation.images.<name>``; a vision-based
tactile sensor is a camera there too.

Each stream keeps its own rate and its own timestamps: the mp4s are written with variable frame
times (a 90 kHz clock), so a tactile camera at 60 fps beside a 30 fps camera, or a frame a device
dropped, keeps its true time, and readers pair by timestamp.

**Appending** keeps every key as the dataset has it: a key's frame rate, codec and frame size
must match the dataset's (``meta/info.json`` states one of each per key, for every episode), and
another is refused with both values named before anything of the episode is kept.

**Kill safety.** An episode's videos are written to hidden ``.partial`` files and renamed when it
ends; the tables are rewritten whole to a temporary file and renamed over the old one, and
``meta/info.json`` is renamed last. A dataset therefore always holds the episodes that ended
before a Ctrl-C or a ``kill -9``; the next :class:`LeRobotWriter` on the same root removes what the
interrupted episode left and appends after the last whole one.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from convitac.data.decode import optional_module
from convitac.errors import DataError, UserError

CLOCK = 90_000  # the mp4 time base: 1/90000 s, the MPEG clock
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
CODECS = {"h264": ("libx264", "yuv420p"), "av1": ("libsvtav1", "yuv420p")}
# A codec as a dataset's info.json may name it (LeRobot writes the codec's name or its encoder's).
CODEC_NAMES = {"libx264": "h264", "avc1": "h264", "libsvtav1": "av1", "libaom-av1": "av1",
               "libdav1d": "av1"}  # fmt: skip
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
STAT_SAMPLES = 64  # frames of each video an episode's image statistics are computed from


def _atomic_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def _atomic_parquet(path: Path, table: Any) -> None:
    pq = optional_module("pyarrow.parquet", "lerobot", "writing LeRobot datasets")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(path)


def _stats(values: np.ndarray) -> dict[str, list[Any]]:
    """LeRobot's per-feature statistics of a (N, ...) numeric column."""
    x = values.astype(np.float64)
    return {
        "min": np.atleast_1d(values.min(0)).tolist(),
        "max": np.atleast_1d(values.max(0)).tolist(),
        "mean": np.atleast_1d(x.mean(0)).tolist(),
        "std": np.atleast_1d(x.std(0)).tolist(),
        "count": [int(len(values))],
    }


def _image_stats(frames: list[np.ndarray], count: int) -> dict[str, list[Any]]:
    """Per-channel statistics of (H, W, 3) uint8 frames, scaled to [0, 1], shaped (3, 1, 1) as
    LeRobot stores an image feature's; ``count`` is the episode's frame count."""
    x = np.stack(frames).astype(np.float64) / 255.0  # (n, H, W, 3)
    per = x.reshape(-1, 3)

    def shaped(v: np.ndarray) -> list[Any]:
        return v.reshape(3, 1, 1).tolist()

    return {
        "min": shaped(per.min(0)),
        "max": shaped(per.max(0)),
        "mean": shaped(per.mean(0)),
        "std": shaped(per.std(0)),
        "count": [int(count)],
    }


def _merge_stats(parts: list[dict[str, list[Any]]]) -> dict[str, list[Any]]:
    """Statistics of the union of episodes (count-weighted mean and pooled variance)."""
    n = np.array([p["count"][0] for p in parts], dtype=np.float64)
    mean = np.array([p["mean"] for p in parts], dtype=np.float64)
    std = np.array([p["std"] for p in parts], dtype=np.float64)
    w = (n / n.sum()).reshape((-1,) + (1,) * (mean.ndim - 1))
    m = (w * mean).sum(0)
    var = (w * (std**2 + (mean - m) ** 2)).sum(0)
    return {
        "min": np.array([p["min"] for p in parts]).min(0).tolist(),
        "max": np.array([p["max"] for p in parts]).max(0).tolist(),
        "mean": m.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(n.sum())],
    }


@dataclass
class _Video:
    """One camera key's mp4 of the episode being recorded."""

    path: Path
    container: Any
    stream: Any
    times: list[float] = field(default_factory=list)
    samples: list[np.ndarray] = field(default_factory=list)
    shape: tuple[int, int] = (0, 0)


class LeRobotWriter:
    """Append episodes to the LeRobot v3.0 dataset at ``root`` (created when absent).

    ``keys`` are the camera keys in order (``observation.images.<name>``), the first the primary
    one whose frames make the rows of the frame table; ``fps`` each key's nominal rate (recorded
    as its ``video.fps``). ``codec`` is ``h264`` (default) or ``av1``. ``sizes`` are the keys'
    frame (height, width) where their sources say, checked against a dataset appended to before
    any frame (the frames themselves are checked as they come).
    """

    def __init__(
        self,
        root: str | Path,
        keys: list[str],
        fps: dict[str, float],
        codec: str = "h264",
        sizes: dict[str, tuple[int, int]] | None = None,
    ) -> None:
        if codec not in CODECS:
            raise UserError(f"--codec must be one of {sorted(CODECS)}, got {codec!r}")
        if len(set(keys)) != len(keys) or not keys:
            raise UserError(f"camera keys must be distinct and at least one, got {keys}")
        self.av = optional_module("av", "lerobot", "writing LeRobot videos")
        self.pa = optional_module("pyarrow", "lerobot", "writing LeRobot datasets")
        self.root, self.keys, self.fps, self.codec = Path(root), list(keys), dict(fps), codec
        self.info: dict[str, Any] | None = None
        self.episodes: list[dict[str, Any]] = []
        self.tasks: list[str] = []
        self.rows: list[dict[str, Any]] = []  # the frame table's rows, every episode
        self.videos: dict[str, _Video] = {}
        self.shapes: dict[str, tuple[int, int]] = {}  # each key's frame (height, width)
        self.task = ""
        self._created_root = not self.root.exists()
        self._open(sizes or {})

    # ---- the dataset as it is on disk -------------------------------------------------------
    def _open(self, sizes: dict[str, tuple[int, int]]) -> None:
        info_path = self.root / "meta" / "info.json"
        if self.root.exists() and not info_path.is_file() and any(self.root.iterdir()):
            if not (self.root / "videos").is_dir():  # a first episode killed: nothing committed
                raise UserError(
                    f"{self.root} exists and is not a LeRobot dataset (no meta/info.json): "
                    "record into a new or empty directory, or into a dataset to append to"
                )
        if info_path.is_file():
            info = json.loads(info_path.read_text())
            if info.get("codebase_version") != "v3.0":
                raise UserError(
                    f"{self.root}: a LeRobot {info.get('codebase_version')} dataset; record "
                    "appends to v3.0 datasets only (record into a new directory)"
                )
            have = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
            if sorted(have) != sorted(self.keys):
                raise UserError(
                    f"{self.root} holds the cameras {have}, this recording {self.keys}: append "
                    "with the same sources (names), or record into a new directory"
                )
            self._check_streams(info, sizes)
            pq = optional_module("pyarrow.parquet", "lerobot", "reading LeRobot datasets")
            self.info = info
            self.episodes = pq.read_table(self.root / EPISODES).to_pylist()
            tasks = pq.read_table(self.root / "meta" / "tasks.parquet").to_pylist()
            col = "task" if tasks and "task" in tasks[0] else "__index_level_0__"
            self.tasks = [str(r[col]) for r in sorted(tasks, key=lambda r: r["task_index"])]
            self.rows = pq.read_table(self.root / DATA_PATH.format(chunk_index=0, file_index=0))
            self.rows = self.rows.to_pylist()
        self._remove_leftovers()

    def _check_streams(self, info: dict[str, Any], sizes: dict[str, tuple[int, int]]) -> None:
        """Each key's frame rate, codec and (where ``sizes`` has it) frame size against the
        dataset's, refused with both named where they differ; the dataset's size is kept in
        :attr:`shapes`, which :meth:`add` holds every frame to."""
        wrong = []
        for key in self.keys:
            feature = info["features"][key]
            video = feature.get("info") or {}
            fps = video.get("video.fps")
            if fps is not None and not math.isclose(float(fps), self.fps[key], rel_tol=1e-4):
                wrong.append(f"{key} at {float(fps):g} fps, this source at {self.fps[key]:g} fps")
            codec = video.get("video.codec")
            if codec and CODEC_NAMES.get(str(codec), str(codec)) != self.codec:
                wrong.append(f"{key} in {codec}, this recording in {self.codec} (--codec)")
            shape = feature.get("shape")
            if shape and len(shape) >= 2:
                self.shapes[key] = (h0, w0) = (int(shape[0]), int(shape[1]))
                h, w = sizes.get(key, (h0, w0))
                if (h - h % 2, w - w % 2) != (h0, w0):
                    wrong.append(f"{key} at {w0}x{h0}, this source at {w}x{h} (width x height)")
        if wrong:
            raise UserError(
                f"{self.root} holds {'; '.join(wrong)}: append at the dataset's rates, sizes and "
                "codec, or record into a new directory"
            )

    def _remove_leftovers(self) -> None:
        """What an interrupted episode left: partial videos, temporary tables, and videos of an
        episode whose tables were never committed."""
        done = len(self.episodes)
        for key in self.keys:
            folder = self.root / "videos" / key / "chunk-000"
            for f in folder.glob(".*") if folder.is_dir() else []:
                f.unlink()
            for f in folder.glob("file-*.mp4") if folder.is_dir() else []:
                if int(f.stem.split("-")[1]) >= done:
                    f.unlink()
        for f in self.root.rglob(".*.tmp"):
            f.unlink()

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    # ---- one episode -----------------------------------------------------------------------
    def begin(self, task: str) -> None:
        """Start an episode labelled ``task`` (its task string)."""
        if self.videos:
            raise RuntimeError("an episode is already being recorded")
        self.task = task
        e = self.num_episodes
        for key in self.keys:
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=e)
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name(f".{path.name}.partial")
            container = self.av.open(str(partial), "w", format="mp4")
            self.videos[key] = _Video(path, container, None)

    def add(self, key: str, t: float, frame: np.ndarray) -> None:
        """One (H, W, 3) uint8 RGB frame of ``key`` at ``t`` seconds from the episode's start
        (strictly after the key's previous frame)."""
        v = self.videos[key]
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise DataError(
                f"{key}: expected an (H, W, 3) uint8 frame, got {frame.dtype} {frame.shape}"
            )
        h, w = frame.shape[:2]
        if v.stream is None:
            lib, pix = CODECS[self.codec]
            v.stream = v.container.add_stream(lib, rate=round(self.fps[key]) or 30)
            v.stream.width, v.stream.height, v.stream.pix_fmt = w - w % 2, h - h % 2, pix
            v.stream.codec_context.time_base = Fraction(1, CLOCK)
            v.stream.time_base = Fraction(1, CLOCK)
            v.shape = (h - h % 2, w - w % 2)
        if (h - h % 2, w - w % 2) != v.shape:
            raise DataError(
                f"{key}: frame size changed from {v.shape} to {(h, w)} within an episode"
            )
        if key in self.shapes and v.shape != self.shapes[key]:
            (h0, w0) = self.shapes[key]
            raise UserError(
                f"{self.root} holds {key} at {w0}x{h0}, this source sends {w}x{h} (width x "
                "height): append at the dataset's size, or record into a new directory"
            )
        pts = int(round(t * CLOCK))
        if v.times and pts <= int(round(v.times[-1] * CLOCK)):
            return  # the same instant again (a device repeating a frame): kept once
        vf = self.av.VideoFrame.from_ndarray(
            np.ascontiguousarray(frame[: v.shape[0], : v.shape[1]]), format="rgb24"
        )
        vf.pts, vf.time_base = pts, Fraction(1, CLOCK)
        for packet in v.stream.encode(vf):
            v.container.mux(packet)
        v.times.append(pts / CLOCK)
        if len(v.samples) < STAT_SAMPLES:
            v.samples.append(frame[: v.shape[0], : v.shape[1]])

    def abort(self) -> None:
        """Drop the episode in progress (nothing of it stays, nor the folders it made)."""
        for v in self.videos.values():
            try:
                v.container.close()
            except Exception:  # an encoder left mid-frame: its file is removed next
                pass
            v.path.with_name(f".{v.path.name}.partial").unlink(missing_ok=True)
            for folder in v.path.parents:
                if folder == self.root or not folder.is_relative_to(self.root):
                    break
                if folder.is_dir() and not any(folder.iterdir()):
                    folder.rmdir()
        self.videos = {}
        if self._created_root and self.root.is_dir() and not any(self.root.iterdir()):
            self.root.rmdir()

    def end(self) -> dict[str, Any]:
        """Finish the episode and commit it; returns its summary (frames and times per key)."""
        primary = self.videos[self.keys[0]]
        empty = [k for k, v in self.videos.items() if not v.times]
        if empty:
            self.abort()
            raise DataError(f"the episode has no frames of {', '.join(empty)}: it was dropped")
        for key, v in self.videos.items():
            for packet in v.stream.encode():
                v.container.mux(packet)
            v.container.close()
            v.path.with_name(f".{v.path.name}.partial").replace(v.path)
            self.shapes.setdefault(key, v.shape)
        e = self.num_episodes
        if self.task not in self.tasks:
            self.tasks.append(self.task)
        task_index = self.tasks.index(self.task)
        start = len(self.rows)
        times = np.asarray(primary.times)
        rows = [
            {"timestamp": float(t), "frame_index": i, "episode_index": e,
             "index": start + i, "task_index": task_index}
            for i, t in enumerate(times)
        ]  # fmt: skip
        self.rows += rows
        episode: dict[str, Any] = {
            "episode_index": e,
            "tasks": [self.task],
            "length": len(rows),
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": start + len(rows),
        }
        for key, v in self.videos.items():
            last = v.times[-1] + 1.0 / self.fps[key]
            episode |= {
                f"videos/{key}/chunk_index": 0,
                f"videos/{key}/file_index": e,
                f"videos/{key}/from_timestamp": 0.0,
                f"videos/{key}/to_timestamp": float(last),
            }
        stats = self._episode_stats(rows)
        for feat, s in stats.items():
            for name, value in s.items():
                episode[f"stats/{feat}/{name}"] = value
        episode |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        self.episodes.append(episode)
        summary = {
            "episode": e,
            "task": self.task,
            "streams": {k: np.asarray(v.times) for k, v in self.videos.items()},
        }
        self.videos = {}
        self._commit()
        return summary

    def _episode_stats(self, rows: list[dict[str, Any]]) -> dict[str, dict[str, list[Any]]]:
        out = {k: _image_stats(v.samples, len(v.times)) for k, v in self.videos.items()}
        for col in FRAME_COLUMNS:
            out[col] = _stats(np.array([r[col] for r in rows]))
        return out

    def _commit(self) -> None:
        """Rewrite the tables (each atomically), then meta/info.json: the commit point."""
        pa = self.pa
        frames = pa.table(
            {
                "timestamp": pa.array([r["timestamp"] for r in self.rows], pa.float32()),
                **{c: pa.array([r[c] for r in self.rows], pa.int64()) for c in FRAME_COLUMNS[1:]},
            }
        )
        _atomic_parquet(self.root / DATA_PATH.format(chunk_index=0, file_index=0), frames)
        _atomic_parquet(self.root / EPISODES, pa.Table.from_pylist(self.episodes))
        tasks = pa.table(
            {"task_index": pa.array(range(len(self.tasks)), pa.int64()), "task": self.tasks}
        )
        _atomic_parquet(self.root / "meta" / "tasks.parquet", tasks)
        feats = [k for k in self.episodes[0] if k.startswith("stats/")]
        names = sorted({k.split("/")[1] for k in feats})
        merged = {}
        for feat in names:
            parts = [
                {s: ep[f"stats/{feat}/{s}"] for s in ("min", "max", "mean", "std", "count")}
                for ep in self.episodes
            ]
            merged[feat] = _merge_stats(parts)
        _atomic_bytes(self.root / "meta" / "stats.json", json.dumps(merged, indent=2).encode())
        _atomic_bytes(self.root / "meta" / "info.json", json.dumps(self._info(), indent=4).encode())

    def _info(self) -> dict[str, Any]:
        pix = CODECS[self.codec][1]
        scalar = {"shape": [1], "names": None}
        features: dict[str, Any] = {}
        old = (self.info or {}).get("features", {})
        for key in self.keys:
            shape = old.get(key, {}).get("shape") or [*self.shapes[key], 3]
            features[key] = {
                "dtype": "video",
                "shape": shape,
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": shape[0],
                    "video.width": shape[1],
                    "video.codec": self.codec,
                    "video.pix_fmt": pix,
                    "video.is_depth_map": False,
                    "video.fps": self.fps[key],
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        features |= {
            "timestamp": {"dtype": "float32", **scalar},
            **{c: {"dtype": "int64", **scalar} for c in FRAME_COLUMNS[1:]},
        }
        n = len(self.episodes)
        self.info = {
            "codebase_version": "v3.0",
            "robot_type": None,
            "total_episodes": n,
            "total_frames": len(self.rows),
            "total_tasks": len(self.tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps[self.keys[0]],
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
        }
        return self.info
