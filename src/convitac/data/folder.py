"""The generic on-disk format for a user's own recordings: ``manifest.csv`` beside image files.

One manifest row per sample::

    split,group,sequence_id,vision,touch,material,hardness,roughness,grasp
    train,mug_03,run12,vision/000000_0.png;vision/000000_1.png,touch/000000_0.png;...,4,1,0,-1

``vision`` and ``touch`` are ``;``-separated frame paths relative to the manifest's folder (any
format PIL reads). ``group`` is the physical object: splits never share one. Label columns are
optional; an empty cell or ``-1`` means unknown.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from convitac.config import TASKS
from convitac.data.sample import UNKNOWN, ArrayDataset, Sample, make_sample

MANIFEST = "manifest.csv"
REQUIRED = ("split", "group", "vision", "touch")


class DataError(ValueError):
    """Bad input data; the message names the file (and row) at fault."""


def image_to_frame(im: Image.Image, size: int | None = None) -> np.ndarray:
    """The one conversion every input goes through: any PIL mode (grayscale, RGBA, palette) to RGB,
    bilinear resize to ``size`` x ``size`` when given, then (3, H, W) uint8."""
    rgb = im.convert("RGB")
    if size is not None and rgb.size != (size, size):
        rgb = rgb.resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(rgb, dtype=np.uint8).transpose(2, 0, 1).copy()


def read_image(path: Path, size: int | None = None, where: str = "") -> np.ndarray:
    """Decode one image as (3, H, W) uint8, resized to ``size`` x ``size`` when given."""
    try:
        with Image.open(path) as im:
            return image_to_frame(im, size)
    except FileNotFoundError:
        raise DataError(f"{where}missing image file {path}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise DataError(f"{where}unreadable image {path}: {e}") from None


def write_folder(ds: ArrayDataset, out: str | Path, splits: dict[str, np.ndarray]) -> Path:
    """Write ``ds`` as PNG frames plus ``manifest.csv``; returns the manifest path."""
    out = Path(out)
    (out / "vision").mkdir(parents=True, exist_ok=True)
    (out / "touch").mkdir(parents=True, exist_ok=True)
    split_of = np.full(len(ds), "", dtype=object)
    for name, idx in splits.items():
        split_of[idx] = name
    rows = []
    for i in range(len(ds)):
        if not split_of[i]:
            continue
        paths = {}
        for mod in ("vision", "touch"):
            frames = getattr(ds, mod)[i]
            names = []
            for f, frame in enumerate(frames):
                rel = f"{mod}/{i:06d}_{f}.png"
                Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0))).save(
                    out / rel, compress_level=1
                )
                names.append(rel)
            paths[mod] = ";".join(names)
        rows.append(
            {
                "split": split_of[i],
                "group": ds.meta["object_id"][i] if "object_id" in ds.meta else i,
                "sequence_id": ds.meta["sequence_id"][i] if "sequence_id" in ds.meta else i,
                **paths,
                **{t: int(ds.labels[t][i]) for t in TASKS},
            }
        )
    manifest = out / MANIFEST
    tmp = manifest.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(
            fh, fieldnames=[*REQUIRED[:2], "sequence_id", *REQUIRED[2:], *TASKS]
        )
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(manifest)
    return manifest


def _parse_label(value: str | None, where: str, column: str) -> int:
    if value is None or value.strip() == "":
        return UNKNOWN
    try:
        label = int(value)
    except ValueError:
        raise DataError(
            f"{where}column {column!r}: expected an integer label or empty, got {value!r}"
        ) from None
    if label < UNKNOWN:
        raise DataError(f"{where}column {column!r}: labels are >= 0 or -1 (unknown), got {label}")
    return label


class FolderDataset:
    """Samples listed in a ``manifest.csv`` (see the module docstring).

    Args:
        root: folder holding ``manifest.csv``, or the manifest path itself.
        split: keep only rows of this split (``None``: all rows).
        image_size: resize frames to this square size (``None``: keep, all must match).
        skip_missing: drop rows whose files are missing instead of failing; ``skipped`` counts them.
    """

    def __init__(
        self,
        root: str | Path,
        split: str | None = None,
        image_size: int | None = None,
        skip_missing: bool = False,
    ) -> None:
        path = Path(root)
        self.manifest = path if path.suffix == ".csv" else path / MANIFEST
        if not self.manifest.is_file():
            raise DataError(f"no manifest: expected {self.manifest}")
        self.root = self.manifest.parent
        self.image_size = image_size
        self.rows: list[dict[str, Any]] = []
        self.skipped: list[str] = []
        with self.manifest.open(newline="") as fh:
            reader = csv.DictReader(fh)
            missing_cols = [c for c in REQUIRED if c not in (reader.fieldnames or [])]
            if missing_cols:
                raise DataError(
                    f"{self.manifest}: missing column(s) {missing_cols}; a manifest needs {list(REQUIRED)}"
                )
            for line, raw in enumerate(reader, start=2):
                where = f"{self.manifest} row {line}: "
                if None in raw:
                    raise DataError(
                        f"{where}more cells than the {len(reader.fieldnames or [])} columns"
                    )
                if split is not None and raw["split"] != split:
                    continue
                row = self._parse_row(raw, where)
                absent = [p for p in row["vision"] + row["touch"] if not p.is_file()]
                if absent:
                    if not skip_missing:
                        raise DataError(
                            f"{where}missing image file {absent[0]}"
                            + (f" (+{len(absent) - 1} more)" if len(absent) > 1 else "")
                        )
                    self.skipped.append(f"{where}missing {absent[0]}")
                    continue
                self.rows.append(row)
        self.vision_frames = self._frame_count("vision")
        self.touch_frames = self._frame_count("touch")

    def _parse_row(self, raw: dict[str, str], where: str) -> dict[str, Any]:
        frames = {}
        for mod in ("vision", "touch"):
            cells = [c.strip() for c in (raw[mod] or "").split(";") if c.strip()]
            if not cells:
                raise DataError(f"{where}column {mod!r} lists no frames")
            frames[mod] = [self.root / c for c in cells]
        labels = {t: _parse_label(raw.get(t), where, t) for t in TASKS}
        if not raw["group"]:
            raise DataError(f"{where}column 'group' (the object id) is empty")
        return {
            "where": where,
            "split": raw["split"],
            "group": raw["group"],
            "sequence_id": raw.get("sequence_id") or str(where),
            **frames,
            "labels": labels,
        }

    def _frame_count(self, mod: str) -> int:
        counts = {len(r[mod]) for r in self.rows}
        if len(counts) > 1:
            raise DataError(
                f"{self.manifest}: rows list different numbers of {mod} frames: {sorted(counts)}"
            )
        return counts.pop() if counts else 0

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> Sample:
        row = self.rows[i]
        out = {}
        for mod in ("vision", "touch"):
            frames = [read_image(p, self.image_size, row["where"]) for p in row[mod]]
            shapes = {f.shape for f in frames}
            if len(shapes) > 1:
                raise DataError(
                    f"{row['where']}{mod} frames differ in size {sorted(shapes)}; set data.image_size"
                )
            out[mod] = torch.from_numpy(np.stack(frames))
        meta = {
            "dataset": "folder",
            "object_id": row["group"],
            "sequence_id": row["sequence_id"],
            "frame": 0,
        }
        return make_sample(out["vision"], out["touch"], row["labels"], meta)

    @property
    def object_ids(self) -> list[str]:
        return [r["group"] for r in self.rows]

    def splits(self) -> dict[str, np.ndarray]:
        names = sorted({r["split"] for r in self.rows})
        return {
            n: np.array([i for i, r in enumerate(self.rows) if r["split"] == n], dtype=np.int64)
            for n in names
        }

    def to_arrays(self, indices: Sequence[int] | np.ndarray | None = None) -> ArrayDataset:
        """Decode rows into an in-memory :class:`ArrayDataset` (for small sets and tests)."""
        idx = range(len(self)) if indices is None else indices
        samples = [self[i] for i in idx]
        if not samples:
            raise DataError(f"{self.manifest}: no samples to load")
        return ArrayDataset(
            vision=np.stack([s["vision"].numpy() for s in samples]),
            touch=np.stack([s["touch"].numpy() for s in samples]),
            labels={t: np.array([s["labels"][t] for s in samples], dtype=np.int64) for t in TASKS},
            meta={k: [s["meta"][k] for s in samples] for k in samples[0]["meta"]},
        )


def write_videos(
    ds: ArrayDataset, out: str | Path, indices: np.ndarray, fps: int = 10
) -> list[Path]:
    """The samples ``indices`` as two streams, ``vision.mp4`` and ``touch.mp4``, plus ``frames.csv``.

    Samples follow each other; a sample's ``N`` frames become ``N`` consecutive video frames (the
    shorter modality repeats its last frame), so a window of the model's frame counts ending on a
    sample's last frame is that sample. ``frames.csv`` gives per frame: ``frame``, ``time_s``,
    ``sample`` (row in the dataset), ``last`` (1 on a sample's last frame) and every task label.
    Encoded losslessly (H.264 in RGB at quantiser 0, ``libx264rgb``), so decoded frames equal the
    PNGs; where the FFmpeg build lacks it, MPEG-4 part 2 at the highest quality with 4:2:0 chroma,
    which at 64 px blurs colour enough to cost a colour-defined material task much accuracy.
    """
    from convitac.data.index import optional_module

    av = optional_module("av", "video", "writing videos")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    v_all, t_all = ds.frames("vision"), ds.frames("touch")
    n = max(v_all.shape[1], t_all.shape[1])
    rows: list[dict[str, Any]] = []
    streams: dict[str, list[np.ndarray]] = {"vision": [], "touch": []}
    for i in indices:
        for k in range(n):
            streams["vision"].append(v_all[i, min(k, v_all.shape[1] - 1)])
            streams["touch"].append(t_all[i, min(k, t_all.shape[1] - 1)])
            f = len(rows)
            rows.append(
                {
                    "frame": f,
                    "time_s": f / fps,
                    "sample": int(i),
                    "last": int(k == n - 1),
                    **{t: int(ds.labels[t][i]) for t in TASKS},
                }
            )
    files = []
    for mod, frames in streams.items():
        path = out / f"{mod}.mp4"
        size = frames[0].shape[-1]
        with av.open(str(path), "w") as c:
            try:
                s = c.add_stream("libx264rgb", rate=fps)
                s.pix_fmt, s.options = "rgb24", {"qp": "0"}
            except Exception:  # noqa: BLE001  (an FFmpeg build without libx264)
                print("note: libx264rgb unavailable; writing lossy MPEG-4 (4:2:0 chroma)")
                s = c.add_stream("mpeg4", rate=fps)
                s.pix_fmt, s.options = "yuv420p", {"qscale": "1"}
            s.width = s.height = size
            for fr in frames:
                img = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(fr.transpose(1, 2, 0)), format="rgb24"
                )
                for p in s.encode(img):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
        files.append(path)
    labels = out / "frames.csv"
    with labels.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    files.append(labels)
    return files
