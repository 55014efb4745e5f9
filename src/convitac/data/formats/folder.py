"""The generic on-disk format for a user's own recordings: ``manifest.csv`` beside image files.

One manifest row per sample::

    split,group,sequence_id,vision,touch,material,hardness,roughness,grasp
    train,mug_03,run12,vision/000000_0.png;vision/000000_1.png,touch/000000_0.png;...,4,1,0,-1

``vision`` and ``touch`` are ``;``-separated frame paths relative to the manifest's folder (any
format PIL reads). ``split`` is ``train``, ``val`` or ``test``. ``group`` is the physical object:
splits never share one (an error otherwise), and no two rows list the same frames. Label columns
are optional; an empty cell or ``-1`` means unknown.

Classes are declared, never inferred from the largest label. ``classes.json`` beside the manifest
gives each task's class names in label order (or just a count)::

    {"material": ["wood", "metal", "fabric"], "hardness": ["soft", "hard"]}

A ``<task>_name`` column (``material_name``) may name each row's class instead; then every label
``0..K-1`` must be named, and one label always carries one name. ``hardness``, ``roughness`` and
``grasp`` are binary unless declared otherwise. A label outside its task's classes is an error
naming the row, column and value.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from convitac.config import TASKS
from convitac.data.decode import optional_module, read_image
from convitac.data.labels import BINARY_NAMES, UNKNOWN
from convitac.errors import DataError, read_text

if TYPE_CHECKING:  # reading a manifest needs no torch (predict --runtime onnxruntime --manifest)
    from convitac.data.sample import ArrayDataset, Sample

MANIFEST = "manifest.csv"
CLASSES = "classes.json"
REQUIRED = ("split", "group", "vision", "touch")
SPLITS = ("train", "val", "test")


def open_manifest(path: Path, required: Sequence[str]) -> tuple[csv.DictReader[str], Any]:
    """A manifest's ``csv.DictReader`` and its open file, checked for emptiness and ``required``
    columns. Every reader of a manifest (training, ``verify``, ``predict``) goes through this."""
    if path.stat().st_size == 0:
        raise DataError(
            f"{path} is empty (0 bytes): expected a header row, e.g. {','.join(REQUIRED)}"
        )
    import io

    from convitac.errors import read_text

    fh = io.StringIO(read_text(path, "manifest "), newline="")  # decoded first: a clear error
    reader = csv.DictReader(fh)
    fields = list(reader.fieldnames or [])
    missing_cols = [c for c in required if c not in fields]
    if missing_cols:
        fh.close()
        raise DataError(
            f"{path}: missing column(s) {missing_cols}; a manifest needs {list(required)} "
            f"(columns found: {fields})"
        )
    return reader, fh


def frame_path(root: Path, cell: str, where: str, allow_outside_root: bool) -> Path:
    """A manifest cell as a path under the dataset's folder; a path outside it (``../``, an
    absolute path) is refused unless allowed."""
    path = root / cell
    rel = os.path.normpath(cell)  # lexical: a symlink inside the folder may point anywhere
    outside = os.path.isabs(cell) or rel == ".." or rel.startswith(".." + os.sep)
    if outside and not allow_outside_root:
        raise DataError(
            f"{where}frame {cell!r} is outside the dataset folder {root}; paths are relative to "
            "the manifest's folder (pass --data.allow_outside_root true to allow it)"
        )
    return path


def clear_folder(out: str | Path) -> list[Path]:
    """Remove what :func:`write_folder` and :func:`write_videos` wrote at ``out`` (the frames the
    old manifest lists, the manifest, ``classes.json``, the videos and ``frames.csv``), and
    nothing else; returns what was removed."""
    out = Path(out)
    removed: list[Path] = []
    manifest = out / MANIFEST
    if manifest.is_file():
        try:
            old = FolderDataset.__new__(FolderDataset)
            rows, _ = old._read(out, allow_outside_root=False)
            frames = {p for r in rows for p in r["vision"] + r["touch"]}
        except DataError:  # an unreadable old manifest: its frames are not ours to guess
            frames = set()
        for f in sorted(frames):
            if f.is_file():
                f.unlink()
                removed.append(f)
    for name in (MANIFEST, CLASSES, "vision.mp4", "touch.mp4", "frames.csv"):
        if (out / name).is_file():
            (out / name).unlink()
            removed.append(out / name)
    for sub in ("vision", "touch"):  # the frame folders, when nothing else is left in them
        d = out / sub
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    return removed


def write_folder(
    ds: ArrayDataset,
    out: str | Path,
    splits: dict[str, np.ndarray],
    classes: dict[str, list[str]] | None = None,
) -> Path:
    """Write ``ds`` as PNG frames plus ``manifest.csv`` and ``classes.json``; returns the manifest.

    ``classes`` names each task's classes (default: ``material_0..`` up to the largest label, the
    binary tasks' usual names).
    """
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
    declared = dict(classes or {})
    for t in TASKS:
        top = int(np.max(ds.labels[t])) if len(ds.labels[t]) else -1
        if t not in declared and top >= 0:
            declared[t] = list(BINARY_NAMES.get(t, [])) or [f"{t}_{i}" for i in range(top + 1)]
    (out / CLASSES).write_text(json.dumps(declared, indent=1) + "\n")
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
        allow_duplicates: drop rows listing the same frames as an earlier row (with a warning).
        check_files: check that every listed frame exists (off: read the manifest's rules and
            classes only).
    """

    def __init__(
        self,
        root: str | Path,
        split: str | None = None,
        image_size: int | None = None,
        skip_missing: bool = False,
        allow_duplicates: bool = False,
        check_files: bool = True,
        allow_outside_root: bool = False,
    ) -> None:
        rows, fields = self._read(root, allow_outside_root)
        self.image_size = image_size
        self.skip_missing = skip_missing
        self.skipped: list[str] = []
        self.duplicates = 0
        self.classes = self._declare_classes(rows, fields)
        for row in rows:
            for t, label in row["labels"].items():
                if label != UNKNOWN and t in self.classes and label >= len(self.classes[t]):
                    raise DataError(
                        f"{row['where']}column {t!r}: label {label} is outside the "
                        f"{len(self.classes[t])} declared {t} classes (0..{len(self.classes[t]) - 1}"
                        f"{self._declared_where(t)})"
                    )
        rows = self._check_splits(rows, allow_duplicates)
        self.rows: list[dict[str, Any]] = []
        for row in rows:
            if split is not None and row["split"] != split:
                continue
            absent = [p for p in row["vision"] + row["touch"] if check_files and not p.is_file()]
            if absent:
                if not skip_missing:
                    raise DataError(
                        f"{row['where']}missing image file {absent[0]}"
                        + (f" (+{len(absent) - 1} more)" if len(absent) > 1 else "")
                    )
                self.skipped.append(f"{row['where']}missing {absent[0]}")
                continue
            self.rows.append(row)
        self.vision_frames = self._frame_count("vision")
        self.touch_frames = self._frame_count("touch")

    @classmethod
    def declared_classes(cls, root: str | Path) -> dict[str, list[str]]:
        """Each task's class names as the manifest at ``root`` declares them (nothing decoded,
        no split or duplicate checks: what the names are, not whether the data is sound)."""
        self = cls.__new__(cls)
        rows, fields = self._read(root, allow_outside_root=True)
        return self._declare_classes(rows, fields)

    def _read(
        self, root: str | Path, allow_outside_root: bool
    ) -> tuple[list[dict[str, Any]], list[str]]:
        """The manifest's rows, parsed, and its columns. Read as UTF-8 (a byte-order mark, as
        spreadsheet programs write it, is allowed), the same way wherever a manifest is read."""
        path = Path(root)
        self.manifest = path if path.suffix == ".csv" else path / MANIFEST
        if not self.manifest.is_file():
            raise DataError(f"no manifest: expected {self.manifest}")
        self.root = self.manifest.parent
        self.allow_outside_root = allow_outside_root
        rows: list[dict[str, Any]] = []
        reader, fh = open_manifest(self.manifest, REQUIRED)
        with fh:
            fields = list(reader.fieldnames or [])
            for line, raw in enumerate(reader, start=2):
                where = f"{self.manifest} row {line}: "
                if None in raw:
                    raise DataError(f"{where}more cells than the {len(fields)} columns")
                rows.append(self._parse_row(raw, where))
        return rows, fields

    def _declared_where(self, task: str) -> str:
        return f", {self.root / CLASSES}" if task in self._from_json else ""

    def _declare_classes(
        self, rows: list[dict[str, Any]], fields: list[str]
    ) -> dict[str, list[str]]:
        """Each task's class names: ``classes.json``, else ``<task>_name`` columns, else binary."""
        declared: dict[str, list[str]] = {}
        self._from_json: set[str] = set()
        file = self.root / CLASSES
        if file.is_file():
            try:
                spec = json.loads(read_text(file))
            except json.JSONDecodeError as e:
                raise DataError(f"{file}: not valid JSON ({e})") from None
            if not isinstance(spec, dict) or set(spec) - set(TASKS):
                raise DataError(
                    f"{file}: expected an object whose keys are tasks {list(TASKS)}, got "
                    + (
                        f"keys {sorted(set(spec) - set(TASKS))}"
                        if isinstance(spec, dict)
                        else type(spec).__name__
                    )
                )
            for t, v in spec.items():
                if isinstance(v, int) and not isinstance(v, bool) and v >= 2:
                    declared[t] = [f"{t}_{i}" for i in range(v)]
                elif isinstance(v, list) and len(v) >= 2 and all(isinstance(n, str) for n in v):
                    if len(set(v)) != len(v):
                        raise DataError(f"{file}: {t!r} names a class twice: {v}")
                    declared[t] = list(v)
                else:
                    raise DataError(
                        f"{file}: {t!r} must be a list of at least 2 class names or a count >= 2, "
                        f"got {v!r}"
                    )
                self._from_json.add(t)
        for t in TASKS:
            col = f"{t}_name"
            if col not in fields:
                continue
            named: dict[int, str] = {}
            for row in rows:
                label, name = row["labels"][t], (row["raw"].get(col) or "").strip()
                if label == UNKNOWN or not name:
                    continue
                if named.setdefault(label, name) != name:
                    raise DataError(
                        f"{row['where']}column {col!r}: label {label} is named {name!r} here and "
                        f"{named[label]!r} on an earlier row"
                    )
                if t in declared and label < len(declared[t]) and declared[t][label] != name:
                    raise DataError(
                        f"{row['where']}column {col!r}: {name!r} disagrees with {file}, which "
                        f"names label {label} {declared[t][label]!r}"
                    )
            if t not in declared and named:
                k = len(named)
                unnamed = sorted(set(range(k)) - set(named))
                if unnamed:
                    raise DataError(
                        f"{self.manifest}: column {col!r} names {k} classes, so labels are "
                        f"0..{k - 1}, but label(s) {unnamed} have no name (got labels "
                        f"{sorted(named)})"
                    )
                declared[t] = [named[i] for i in range(k)]
        for t in TASKS:
            if t in declared:
                continue
            labelled = [r for r in rows if r["labels"][t] != UNKNOWN]
            if t in BINARY_NAMES:
                declared[t] = list(BINARY_NAMES[t])
            elif labelled:
                top = max(r["labels"][t] for r in labelled)
                raise DataError(
                    f"{self.manifest}: column {t!r} has labels (up to {top}) but its classes are "
                    f'not declared: write {file} as {{"{t}": ["name of 0", "name of 1", '
                    f"...]}} (or a count), or add a {t}_name column"
                )
        return declared

    def _check_splits(
        self, rows: list[dict[str, Any]], allow_duplicates: bool
    ) -> list[dict[str, Any]]:
        """Known split names, no group in two splits, no two rows with the same frames."""
        for row in rows:
            if row["split"] not in SPLITS:
                raise DataError(
                    f"{row['where']}column 'split': unknown split {row['split']!r} "
                    f"(expected one of {list(SPLITS)})"
                )
        owner: dict[str, dict[str, Any]] = {}
        for row in rows:
            first = owner.setdefault(row["group"], row)
            if first["split"] != row["split"]:
                raise DataError(
                    f"{row['where']}group {row['group']!r} is in split {row['split']!r} but "
                    f"{first['where'].rstrip(': ')} put it in {first['split']!r}: splits must not "
                    "share an object"
                )
        seen: dict[tuple[str, ...], dict[str, Any]] = {}
        kept = []
        for row in rows:
            key = (
                tuple(str(p) for p in row["vision"]) + ("|",) + tuple(str(p) for p in row["touch"])
            )
            if key in seen:
                first = seen[key]
                if first["labels"] != row["labels"] or first["split"] != row["split"]:
                    differ = [t for t in TASKS if first["labels"][t] != row["labels"][t]]
                    raise DataError(
                        f"{row['where']}lists the same frames as {first['where'].rstrip(': ')} "
                        "with other labels ("
                        + ", ".join(
                            f"{t} {first['labels'][t]} there, {row['labels'][t]} here"
                            for t in differ
                        )
                        + "): which one is right? (a duplicate is dropped only when it agrees)"
                    )
                if not allow_duplicates:
                    raise DataError(
                        f"{row['where']}lists the same frames as "
                        f"{first['where'].rstrip(': ')}: a duplicate row (pass "
                        "--data.allow_duplicates true to drop duplicates with a warning)"
                    )
                self.duplicates += 1
                continue
            seen[key] = row
            kept.append(row)
        if self.duplicates:
            print(
                f"warning: {self.manifest}: dropped {self.duplicates} duplicate row(s) "
                "(data.allow_duplicates true)"
            )
        return kept

    def _parse_row(self, raw: dict[str, str], where: str) -> dict[str, Any]:
        frames = {}
        for mod in ("vision", "touch"):
            cells = [c.strip() for c in (raw[mod] or "").split(";") if c.strip()]
            if not cells:
                raise DataError(f"{where}column {mod!r} lists no frames")
            frames[mod] = [frame_path(self.root, c, where, self.allow_outside_root) for c in cells]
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
            "raw": raw,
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
        from convitac.data.sample import make_sample

        row = self.rows[i]
        out = {}
        for mod in ("vision", "touch"):
            frames = [read_image(p, self.image_size, row["where"]) for p in row[mod]]
            shapes = {f.shape for f in frames}
            if len(shapes) > 1:
                raise DataError(
                    f"{row['where']}{mod} frames differ in size {sorted(shapes)}; set data.image_size"
                )
            out[mod] = np.stack(frames)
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
        from convitac.data.sample import ArrayDataset

        idx = range(len(self)) if indices is None else indices
        samples = []
        for i in idx:
            try:
                samples.append(self[i])
            except DataError as e:  # unreadable or truncated image
                if not self.skip_missing:
                    raise
                self.skipped.append(str(e))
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
