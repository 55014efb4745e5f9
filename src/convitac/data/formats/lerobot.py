"""LeRobot datasets (format v3.0 and v2.1) as visual-tactile samples: ``--data.dataset lerobot``.

Read with pyarrow (the parquet tables) and PyAV (the videos) rather than the ``lerobot`` package:
``lerobot`` pins torch below what convitac supports, its default video reader (torchcodec) needs a
system FFmpeg, and what a sample needs (the episode table, the frame table, the videos' frame
times) is a few documented files. The writer's own output is the test fixture
(``tests/data/fixtures/lerobot``).

Layouts (``meta/info.json`` says which, ``codebase_version``):

* v3.0: ``meta/episodes/chunk-XXX/file-XXX.parquet`` (per episode: ``length``, ``tasks``, its data
  file, and per video key its file and ``from_timestamp``/``to_timestamp`` inside it: several
  episodes share one mp4), ``meta/tasks.parquet``, frames in ``data/chunk-XXX/file-XXX.parquet``.
* v2.1: ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet and one mp4 per episode.

LeRobot has no tactile feature type: a vision-based tactile sensor is recorded as a camera,
``observation.images.<name>``. ``--data.vision_key`` names the camera, ``--data.touch_key`` one
tactile camera or two, comma-separated (two fingers: their frames are concatenated, first key
first, into a touch sequence of ``2 * Nt`` frames).

Windows: each sample ends at a camera frame ``j`` of an episode and holds ``Nv`` camera frames
``data.frame_stride`` apart; consecutive samples' last frames are ``data.window_stride`` apart.
The touch frames are paired **by timestamp** (the videos' own frame times, so a tactile stream at
another rate than the camera pairs correctly): ``Nt`` times evenly spaced over the camera window
(over ``Nt - 1`` camera strides when ``Nv`` is 1), each the nearest tactile frame; a time with no
tactile frame within half a tactile frame period is a gap. At equal rates this is the camera's
own frame indices.

Labels (``--data.labels``), for the task ``--data.task``:

* ``task``: the episode's task string, mapped to a class by ``--data.label_map`` (a JSON or YAML
  object ``{task string: class name}``); without a map each task string is its own class, in
  ``task_index`` order;
* ``feature:NAME``: a column of the frame table, its value at the window's last camera frame
  (integers are class indices; strings are class names, mapped by ``--data.label_map`` if given);
* a CSV file: ``episode_index`` and one column per task (class names or integers), optionally
  ``object``.

Split groups are episodes, or the ``object`` column where the labels CSV or the frame table has
one (windows of one object never straddle train and test).
"""

from __future__ import annotations

import csv
import functools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from convitac.config import DataConfig
from convitac.data.decode import optional_module
from convitac.data.formats.index import Entry, Frame, Problem
from convitac.errors import DataError, UserError, read_text

VERSIONS = ("v3.0", "v2.1")


@dataclass
class Episode:
    """One episode of a LeRobot dataset: where its frames and videos are."""

    index: int
    length: int
    tasks: list[str]
    data_file: Path
    rows: tuple[int, int] | None  # v3.0: [from, to) of the global frame index in data_file
    videos: dict[str, tuple[Path, float, float]] = field(
        default_factory=dict
    )  # key -> file, from, to


@dataclass
class Layout:
    """What ``meta/`` says of a LeRobot dataset."""

    root: Path
    version: str
    fps: float
    features: dict[str, Any]
    tasks: list[str]  # task strings in task_index order
    episodes: list[Episode]

    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def image_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "image"]

    def key_fps(self, key: str) -> float:
        info = self.features[key].get("info") or {}
        return float(info.get("video.fps") or self.fps)


def _json(path: Path) -> Any:
    try:
        return json.loads(read_text(path))
    except FileNotFoundError:
        raise DataError(f"not a LeRobot dataset: {path} is missing") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DataError(f"LeRobot v2.1 dataset: {path} is missing")
    out = []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DataError(f"{path} line {n}: not valid JSON ({e})") from None
    return out


def _parquet(path: Path, columns: list[str] | None = None) -> Any:
    pq = optional_module("pyarrow.parquet", "lerobot", "reading LeRobot datasets")
    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise DataError(f"LeRobot dataset: {path} is missing") from None
    except Exception as e:  # pyarrow raises its own ArrowInvalid / OSError kinds
        raise DataError(f"{path}: unreadable parquet ({str(e)[:120]})") from None


def read_layout(root: str) -> Layout:
    """Parse ``meta/`` of the dataset at ``root`` (v3.0 or v2.1)."""
    base = Path(root)
    info = _json(base / "meta" / "info.json")
    version = str(info.get("codebase_version", ""))
    if version not in VERSIONS:
        raise DataError(
            f"{base / 'meta/info.json'}: codebase_version {version!r}; convitac reads LeRobot "
            f"datasets of format {' and '.join(VERSIONS)}"
        )
    features = dict(info.get("features") or {})
    fps = float(info["fps"])
    if version == "v3.0":
        tasks_table = _parquet(base / "meta" / "tasks.parquet").to_pylist()
        col = "task" if tasks_table and "task" in tasks_table[0] else "__index_level_0__"
        tasks = [str(r[col]) for r in sorted(tasks_table, key=lambda r: r["task_index"])]
        episodes = []
        for path in sorted((base / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            for r in _parquet(path).to_pylist():
                ep = Episode(
                    int(r["episode_index"]),
                    int(r["length"]),
                    [str(t) for t in r.get("tasks") or []],
                    base
                    / info["data_path"].format(
                        chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
                    ),
                    (int(r["dataset_from_index"]), int(r["dataset_to_index"])),
                )
                for key in [k for k, f in features.items() if f.get("dtype") == "video"]:
                    if f"videos/{key}/chunk_index" not in r:
                        continue
                    file = base / info["video_path"].format(
                        video_key=key,
                        chunk_index=r[f"videos/{key}/chunk_index"],
                        file_index=r[f"videos/{key}/file_index"],
                    )
                    ep.videos[key] = (
                        file,
                        float(r[f"videos/{key}/from_timestamp"]),
                        float(r[f"videos/{key}/to_timestamp"]),
                    )
                episodes.append(ep)
        if not episodes:
            raise DataError(f"LeRobot dataset {base}: no meta/episodes/chunk-*/file-*.parquet")
    else:
        tasks_rows = _jsonl(base / "meta" / "tasks.jsonl")
        tasks = [str(r["task"]) for r in sorted(tasks_rows, key=lambda r: r["task_index"])]
        size = int(info.get("chunks_size", 1000))
        episodes = []
        for r in _jsonl(base / "meta" / "episodes.jsonl"):
            e = int(r["episode_index"])
            chunk = e // size
            ep = Episode(
                e,
                int(r["length"]),
                [str(t) for t in r.get("tasks") or []],
                base / info["data_path"].format(episode_chunk=chunk, episode_index=e),
                None,
            )
            for key in [k for k, f in features.items() if f.get("dtype") == "video"]:
                file = base / info["video_path"].format(
                    episode_chunk=chunk, video_key=key, episode_index=e
                )
                ep.videos[key] = (file, 0.0, float("inf"))
            episodes.append(ep)
    episodes.sort(key=lambda ep: ep.index)
    return Layout(base, version, fps, features, tasks, episodes)


def video_times(path: Path) -> np.ndarray:
    """Presentation times (s) of every frame of a video, in order (read from packets, no decode)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DataError(f"missing video {path}") from None
    return _video_times(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=256)
def _video_times(path: Path, mtime_ns: int, size: int) -> np.ndarray:
    av = optional_module("av", "video", "reading LeRobot videos")
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            pts = sorted(
                float(p.pts * s.time_base) for p in c.demux(s) if p.pts is not None and p.size
            )
    except (av.error.FFmpegError, OSError, IndexError) as e:  # type: ignore[attr-defined]
        raise DataError(f"unreadable video {path}: {str(e)[:120]}") from None
    return np.asarray(pts, dtype=np.float64)


def episode_stream(ep: Episode, key: str, fps: float) -> tuple[Path, np.ndarray, np.ndarray]:
    """A video key's frames in one episode: (file, frame numbers in the file, times from the
    episode's start)."""
    path, start, end = ep.videos[key]
    t = video_times(path)
    tol = 0.25 / fps
    keep = np.flatnonzero((t >= start - tol) & (t < end - tol))
    return path, keep, t[keep] - start


def window_plan(
    cam_times: np.ndarray,
    touch_times: list[np.ndarray],
    touch_fps: list[float],
    nv: int,
    nt: int,
    stride: int,
    window_stride: int,
    cam_fps: float,
) -> tuple[list[tuple[list[int], list[list[int]]]], list[tuple[int, str]]]:
    """Which frames each window of one episode holds, by position in each stream.

    Returns the windows as ``(camera positions, [touch positions per tactile key])`` and the
    windows dropped as ``(last camera position, why)`` (a tactile gap). Like the first ``Nv - 1``
    camera frames, camera frames whose touch window would begin before the tactile stream does
    end no window. Pure: the test of timestamp
    pairing calls it with known times.
    """
    windows, gaps = [], []
    first = (nv - 1) * stride
    span_steps = (nv - 1) if nv > 1 else (nt - 1)
    for j in range(first, len(cam_times), window_stride):
        cams = [j - (nv - 1 - k) * stride for k in range(nv)]
        end = cam_times[j]
        span = span_steps * stride / cam_fps
        want = np.linspace(end - span, end, nt) if nt > 1 else np.array([end])
        starts = [
            t[0] - 0.5 / f - 1e-3 for t, f in zip(touch_times, touch_fps, strict=True) if len(t)
        ]
        if starts and want[0] < max(starts):
            continue  # the touch window would begin before the stream does: not a window yet
        picked, why = [], ""
        for times, fps in zip(touch_times, touch_fps, strict=True):
            if len(times) == 0:
                why = "no tactile frames"
                break
            pos = np.searchsorted(times, want).clip(1, len(times) - 1)
            near = np.where(
                np.abs(times[pos - 1] - want) <= np.abs(times[pos] - want), pos - 1, pos
            )
            near = np.where(len(times) == 1, 0, near)
            err = np.abs(times[near] - want)
            if (err > 0.5 / fps + 1e-3).any():
                bad = float(want[int(err.argmax())])
                why = f"no tactile frame within half a frame of t={bad:.3f} s"
                break
            picked.append([int(p) for p in near])
        if why:
            gaps.append((j, why))
        else:
            windows.append((cams, picked))
    return windows, gaps


def _keys(data: DataConfig, layout: Layout) -> tuple[str, list[str]]:
    have = layout.video_keys()
    images = layout.image_keys()
    listing = f"its video features: {have or 'none'}" + (
        f"; image features (stored in the parquet files, not read by convitac yet): {images}"
        if images
        else ""
    )
    if not data.vision_key or not data.touch_key:
        raise UserError(
            f"lerobot dataset {layout.root}: name the camera and the tactile sensor(s) with "
            f"--data.vision_key and --data.touch_key (two fingers: KEY1,KEY2); {listing}"
        )
    touch = [k.strip() for k in str(data.touch_key).split(",") if k.strip()]
    if len(touch) > 2:
        raise UserError(f"--data.touch_key takes one or two keys, got {len(touch)}: {touch}")
    for k in [data.vision_key, *touch]:
        if k not in have:
            raise UserError(f"lerobot dataset {layout.root}: no video feature {k!r}; {listing}")
    if data.vision_key in touch or len(set(touch)) < len(touch):
        raise UserError(
            f"--data.vision_key {data.vision_key} and --data.touch_key {data.touch_key} name the "
            "same stream twice: each modality needs its own camera feature"
        )
    return str(data.vision_key), touch


def _read_map(path: str | None) -> dict[str, str] | None:
    if not path:
        return None
    p = Path(path)
    if not p.is_file():
        raise UserError(f"--data.label_map {p}: no such file")
    if p.suffix in (".yaml", ".yml"):
        import yaml

        obj = yaml.safe_load(read_text(p))
    else:
        try:
            obj = json.loads(read_text(p))
        except json.JSONDecodeError as e:
            raise DataError(f"--data.label_map {p}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise DataError(f"--data.label_map {p}: expected an object {{value: class name}}")
    return {str(k): str(v) for k, v in obj.items()}


def _read_csv(path: Path) -> tuple[dict[int, dict[str, str]], list[str]]:
    if not path.is_file():
        raise UserError(f"--data.labels {path}: no such file (task, feature:NAME or a CSV file)")
    import io

    from convitac.errors import read_text

    with io.StringIO(read_text(path, "--data.labels "), newline="") as f:
        reader = csv.DictReader(f)
        cols = list(reader.fieldnames or [])
        if "episode_index" not in cols:
            raise DataError(f"{path}: needs an episode_index column (it has {cols})")
        rows: dict[int, dict[str, str]] = {}
        for n, r in enumerate(reader, 2):
            try:
                e = int(r["episode_index"])
            except (TypeError, ValueError):
                raise DataError(
                    f"{path} line {n}: episode_index {r['episode_index']!r} is not an integer"
                ) from None
            if e in rows:
                raise DataError(f"{path} line {n}: episode {e} is listed twice")
            rows[e] = {k: (v or "").strip() for k, v in r.items()}
    return rows, cols


def _frame_table(path: Path, columns: list[str]) -> dict[str, np.ndarray]:
    table = _parquet(path)
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: no column {missing} (it has {table.column_names})")
    out = {}
    for c in columns:
        values = table.column(c).to_pylist()
        out[c] = np.asarray(
            [v[0] if isinstance(v, list) and len(v) == 1 else v for v in values], dtype=object
        )
    return out


def _label_source(
    root: str, labels: str, label_map: str | None, task: str
) -> tuple[str, Any, dict[str, list[str]], dict[int, str]]:
    """(kind, per-episode or per-frame value lookup, class names per task, episode -> object)."""
    layout = read_layout(root)
    mapping = _read_map(label_map)
    objects: dict[int, str] = {}
    if labels == "task":
        names = sorted(set(mapping.values())) if mapping else list(layout.tasks)
        values = {}
        for ep in layout.episodes:
            t = ep.tasks[0] if len(ep.tasks) == 1 else None
            values[ep.index] = (mapping.get(t) if mapping else t) if t is not None else None
        return "task", values, {task: names}, objects
    if labels.startswith("feature:"):
        col = labels.split(":", 1)[1]
        if col not in layout.features:
            raise UserError(
                f"--data.labels {labels}: the dataset has no feature {col!r} "
                f"(features: {sorted(layout.features)})"
            )
        seen: list[str] = []
        for path in sorted({ep.data_file for ep in layout.episodes}):
            seen += [str(v) for v in _frame_table(path, [col])[col]]
        mapped = [mapping.get(v, v) for v in seen] if mapping else seen
        from convitac.data.sample import classes_of_values

        names = classes_of_values(task, mapped, f"--data.labels {labels}") or [f"{task}_0"]
        return "feature", (col, mapping), {task: names}, objects
    rows, cols = _read_csv(Path(labels))
    from convitac.config import TASKS

    tasks = [c for c in cols if c in TASKS]
    if not tasks:
        raise DataError(f"{labels}: no column named after a task {TASKS} (it has {cols})")
    from convitac.data.sample import classes_of_values

    declared: dict[str, list[str]] = {}
    for t in tasks:
        vals = [r[t] for r in rows.values() if r[t] != ""]
        declared[t] = classes_of_values(t, vals, f"--data.labels {labels}") or [f"{t}_0", f"{t}_1"]
    if "object" in cols:
        objects = {e: r["object"] for e, r in rows.items() if r["object"]}
    return "csv", rows, declared, objects


def class_names(data: DataConfig) -> dict[str, list[str]]:
    """Each task's class names as this dataset's labels declare them (a ``data prepare`` cache
    keeps those it was built with: its labels are indices into them)."""
    if data.cache and (Path(data.cache) / "cache.json").is_file():
        head = json.loads(read_text(Path(data.cache) / "cache.json"))
        if isinstance(head.get("class_names"), dict):
            return {t: list(v) for t, v in head["class_names"].items()}
    if not data.root:
        return {}
    return _label_source(str(data.root), str(data.labels), data.label_map, data.task)[2]


def _label_of(value: str, names: list[str], task: str, where: str) -> int:
    """A label value (a class name, or an integer where the classes are unnamed) -> its index."""
    if value in names:
        return names.index(value)
    from convitac.data.sample import BINARY_NAMES

    unnamed = names == [f"{task}_{i}" for i in range(len(names))] or names == BINARY_NAMES.get(task)
    if unnamed and value.lstrip("-").isdigit() and 0 <= int(value) < len(names):
        return int(value)
    raise DataError(f"{where}: label {value!r} is none of the declared {task} classes {names}")


def index(data: DataConfig, verify_images: bool = False) -> tuple[list[Entry], list[Problem]]:
    """Every window of every episode as an :class:`Entry` (frames by video file and frame number)."""
    if not data.root:
        raise UserError("dataset lerobot needs --data.root: the dataset directory (meta/info.json)")
    root = str(Path(data.root).resolve())
    layout = read_layout(root)
    vkey, tkeys = _keys(data, layout)
    kind, source, declared, objects = _label_source(
        root, str(data.labels), data.label_map, data.task
    )
    nv, nt, stride = data.vision_frames, data.touch_frames, data.frame_stride
    need = (nv - 1) * stride + 1
    entries: list[Entry] = []
    problems: list[Problem] = []
    tables: dict[Path, dict[str, np.ndarray]] = {}
    feature = source[0] if kind == "feature" else None

    def windows_of(frames: int) -> int:
        """The windows an episode of ``frames`` camera frames gives (what a problem loses)."""
        return max(0, (frames - need) // max(1, data.window_stride) + 1)

    if kind == "csv" and verify_images:  # `data verify`: label rows of episodes not there
        for e in sorted(set(source) - {ep.index for ep in layout.episodes}):
            problems.append(
                Problem("unknown_episode", str(data.labels), f"episode {e} is not in the dataset")
            )
    object_col = "object" if "object" in layout.features and not objects else None
    for ep in layout.episodes:
        where = f"{layout.root} episode {ep.index}"
        missing = [k for k in [vkey, *tkeys] if k not in ep.videos]
        if missing:
            problems.append(
                Problem("missing_key", where, f"no video for {missing}", windows_of(ep.length))
            )
            continue
        try:
            cam_path, cam_frames, cam_t = episode_stream(ep, vkey, layout.key_fps(vkey))
            touch = [episode_stream(ep, k, layout.key_fps(k)) for k in tkeys]
        except DataError as e:
            problems.append(Problem("unreadable_video", where, str(e)[:160], windows_of(ep.length)))
            continue
        if len(cam_t) < need:
            problems.append(
                Problem(
                    "short_episode",
                    where,
                    f"{len(cam_t)} camera frames; a window of {nv} frames {stride} apart needs {need}",
                )
            )
            continue
        # labels: per episode, or per frame from the frame table
        ep_labels: dict[str, int] = {}
        frame_values = None
        cols = [c for c in (feature, object_col) if c]
        if cols or kind == "feature":
            if ep.data_file not in tables:
                tables[ep.data_file] = _frame_table(
                    ep.data_file, ["episode_index", "frame_index", *cols]
                )
            tab = tables[ep.data_file]
            rows = np.flatnonzero(tab["episode_index"].astype(np.int64) == ep.index)
            order = rows[np.argsort(tab["frame_index"][rows].astype(np.int64))]
            if feature:
                frame_values = [str(v) for v in tab[feature][order]]
            group = str(tab[object_col][order[0]]) if object_col and len(order) else None
        else:
            group = None
        group = objects.get(ep.index, group) or f"episode_{ep.index}"
        try:
            if kind == "task":
                value = source.get(ep.index)
                if value is None:
                    why = (
                        f"task {ep.tasks[0]!r} is not in --data.label_map"
                        if len(ep.tasks) == 1
                        else f"{len(ep.tasks)} tasks {ep.tasks}; one is needed to label it"
                    )
                    problems.append(Problem("no_label", where, why))
                    continue
                ep_labels[data.task] = _label_of(value, declared[data.task], data.task, where)
            elif kind == "csv":
                row = source.get(ep.index)
                if row is None:
                    problems.append(Problem("no_label", where, f"not in {data.labels}"))
                    continue
                for t, names in declared.items():
                    if row[t] != "":
                        ep_labels[t] = _label_of(
                            row[t], names, t, f"{data.labels} episode {ep.index}"
                        )
                if data.task not in ep_labels:
                    problems.append(Problem("no_label", where, f"no {data.task} in {data.labels}"))
                    continue
        except DataError as e:
            problems.append(Problem("bad_label", where, str(e)))
            continue
        windows, gaps = window_plan(
            cam_t,
            [tt for _, _, tt in touch],
            [layout.key_fps(k) for k in tkeys],
            nv,
            nt,
            stride,
            data.window_stride,
            layout.key_fps(vkey),
        )
        problems += [Problem("touch_gap", f"{where} frame {j}", why) for j, why in gaps]
        for cams, picked in windows:
            labels = dict(ep_labels)
            if frame_values is not None:
                row = min(cams[-1], len(frame_values) - 1)
                value = frame_values[row]
                mapping = source[1]
                value = mapping.get(value, value) if mapping else value
                try:
                    labels[data.task] = _label_of(
                        value, declared[data.task], data.task, f"{where} frame {row}"
                    )
                except DataError as e:
                    problems.append(Problem("bad_label", f"{where} frame {row}", str(e)))
                    continue
            vision = [Frame("video", cam_path, int(cam_frames[c])) for c in cams]
            tframes = [
                Frame("video", path, int(frames[p]))
                for (path, frames, _), pos in zip(touch, picked, strict=True)
                for p in pos
            ]
            meta = {
                "dataset": "lerobot",
                "object_id": group,
                "sequence_id": f"episode_{ep.index}",
                "frame": cams[-1],
                "split": "",
            }
            entries.append(Entry(str(cam_path), vision, tframes, labels, meta))
    return entries, problems


PROTOCOLS = {
    "default": (
        "random",
        "random split by episode, or by the object column of the labels or frames "
        "(data.test_fraction, data.split_seed)",
    ),
}
USES_FRAME_COUNTS = True
CACHE_KEYS = ("vision_key", "touch_key", "labels", "label_map", "task", "window_stride")


def num_classes() -> dict[str, Any]:
    return {}  # declared by the labels: see class_names(data)
