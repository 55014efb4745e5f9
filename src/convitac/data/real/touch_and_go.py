"""Touch and Go (Yang et al. 2022): GelSight touches of natural scenes, with a camera view.

Tree as downloaded (``--data.root``)::

    label.txt  category_reference.txt  train.txt  test.txt  train_rough.txt  test_rough.txt
    dataset/<YYYYMMDD_HHMMSS>/video.mp4  gelsight.mp4  time1.npy  time2.npy
                              video_frame/%010d.jpg    gelsight_frame/%010d.jpg  (once extracted)

Split lists hold ``<dir>/<%010d>.jpg,<label>`` lines: material ids (-1 "Inconclusive" is skipped)
in ``train.txt``/``test.txt``, 1 = rough / 0 = smooth in ``*_rough.txt``. They are looked up in the
root, or in ``--data.split_file DIR``. Hard/soft has no file: soft is derived from the material
(Leather, Synthetic Fabric, Natural Fabric, Paper, Grass), as peers do. A sample's frames are the
listed frame and the frames before it in the same touch run (consecutive listed indices), vision
and touch paired by frame index. Frames are read from the extracted folders when present, else
from the videos (``convitac data prepare`` decodes them).
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path
from typing import Any

from convitac.config import DataConfig
from convitac.data.formats.index import Entry, Frame, Problem, check_images
from convitac.errors import DataError, read_text

MATERIALS = (
    "Concrete",
    "Plastic",
    "Glass",
    "Wood",
    "Metal",
    "Brick",
    "Tile",
    "Leather",
    "Synthetic Fabric",
    "Natural Fabric",
    "Rubber",
    "Paper",
    "Tree",
    "Grass",
    "Soil",
    "Rock",
    "Gravel",
    "Sand",
    "Plants",
    "Others",
)
SOFT = frozenset({7, 8, 9, 11, 13})  # Leather, Synthetic Fabric, Natural Fabric, Paper, Grass
LISTS = {"material": ("train.txt", "test.txt"), "roughness": ("train_rough.txt", "test_rough.txt")}
SPLITS = ("train", "test")
_LINE = re.compile(r"^\s*(?P<dir>[^,/\s]+)/(?P<idx>\d+)\.(?:jpg|png)\s*,\s*(?P<label>-?\d+)\s*$")


def parse_category_reference(path: Path) -> dict[int, str]:
    """Read ``category_reference.txt`` robustly (quotes, stray punctuation, odd spacing)."""
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        m = re.search(
            r"(-?\d+)\W+([A-Za-z][A-Za-z ]*[A-Za-z])", line.replace("'", " ").replace('"', " ")
        )
        if m:
            out[int(m.group(1))] = m.group(2).strip()
    return out


def _list_dir(data: DataConfig, root: Path) -> Path:
    return Path(data.split_file) if data.split_file else root


def read_split_list(
    path: Path, labels_range: range, problems: list[Problem]
) -> list[tuple[str, int, int]]:
    """``[(dir, frame, label)]`` from one list; bad lines become problems, -1 labels are skipped."""
    rows = []
    for n, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        m = _LINE.match(line)
        if not m:
            problems.append(Problem("bad_split_line", f"{path}:{n}", line.strip()[:60]))
            continue
        label = int(m.group("label"))
        if label == -1:
            continue  # "Inconclusive"
        if label not in labels_range:
            problems.append(
                Problem(
                    "bad_label",
                    f"{path}:{n}",
                    f"label {label} outside {labels_range.start}..{labels_range.stop - 1}",
                )
            )
            continue
        rows.append((m.group("dir"), int(m.group("idx")), label))
    return rows


def _runs(indices: list[int]) -> dict[int, tuple[int, int]]:
    """Map each listed frame to the (first, last) frame of its run of consecutive indices."""
    out, s = {}, sorted(set(indices))
    start = 0
    for i in range(1, len(s) + 1):
        if i == len(s) or s[i] != s[i - 1] + 1:
            for j in range(start, i):
                out[s[j]] = (s[start], s[i - 1])
            start = i
    return out


def window(idx: int, run: tuple[int, int], n: int, stride: int) -> list[int]:
    """``n`` frame indices ending at ``idx``, shifted to stay inside the touch run."""
    first, last = run
    start = max(first, idx - (n - 1) * stride)
    if start + (n - 1) * stride > last:
        start = max(first, last - (n - 1) * stride)
    return [min(last, start + k * stride) for k in range(n)]


def _frame_source(run_dir: Path, folder: str, video: str, idx: int) -> Frame | None:
    frames = run_dir / folder
    if frames.is_dir():
        for ext in ("jpg", "png"):
            p = frames / f"{idx:010d}.{ext}"
            if p.is_file():
                return Frame("file", p)
        return Frame("file", frames / f"{idx:010d}.jpg")  # reported missing by the caller
    if (run_dir / video).is_file():
        return Frame("video", run_dir / video, idx)
    return None


def index(data: DataConfig, verify_images: bool = False) -> tuple[list[Entry], list[Problem]]:
    """Walk a Touch and Go tree: one entry per listed frame, every problem found on the way."""
    if not data.root:
        raise DataError("touch_and_go needs data.root: the directory holding dataset/")
    root = Path(data.root)
    problems: list[Problem] = []
    if not (root / "dataset").is_dir():
        problems.append(Problem("missing_folder", str(root / "dataset")))
        return [], problems
    lists = _list_dir(data, root)
    labelled: dict[tuple[str, str, int], dict[str, int]] = defaultdict(dict)
    for task, files in LISTS.items():
        for split, name in zip(SPLITS, files, strict=True):
            path = lists / name
            if not path.is_file():
                if task == "material":
                    problems.append(Problem("missing_split_list", str(path)))
                continue
            rng = range(len(MATERIALS)) if task == "material" else range(2)
            for d, idx, label in read_split_list(path, rng, problems):
                labelled[(split, d, idx)][task] = label
    by_dir: dict[tuple[str, str], list[int]] = defaultdict(list)
    for split, d, idx in labelled:
        by_dir[(split, d)].append(idx)
    entries: list[Entry] = []
    missing_dirs: set[str] = set()
    for (split, d), indices in sorted(by_dir.items()):
        run_dir = root / "dataset" / d
        if not run_dir.is_dir():
            if d not in missing_dirs:
                problems.append(
                    Problem("missing_folder", str(run_dir), "listed in the split lists")
                )
                missing_dirs.add(d)
            continue
        runs = _runs(indices)
        for idx in sorted(indices):
            labels = dict(labelled[(split, d, idx)])
            if "material" in labels:
                labels["hardness"] = 0 if labels["material"] in SOFT else 1
            frames: dict[str, list[Frame]] = {}
            ok = True
            for mod, folder, video, n in (
                ("vision", "video_frame", "video.mp4", data.vision_frames),
                ("touch", "gelsight_frame", "gelsight.mp4", data.touch_frames),
            ):
                srcs = [
                    _frame_source(run_dir, folder, video, j)
                    for j in window(idx, runs[idx], n, data.frame_stride)
                ]
                if any(s is None for s in srcs):
                    problems.append(
                        Problem("missing_video", str(run_dir / video), f"and no {folder}/")
                    )
                    ok = False
                    break
                frames[mod] = [s for s in srcs if s is not None]
            if not ok:
                continue
            entries.append(
                Entry(
                    unit=f"{d}",
                    vision=frames["vision"],
                    touch=frames["touch"],
                    labels=labels,
                    meta={
                        "dataset": "touch_and_go",
                        "object_id": d,
                        "sequence_id": f"{d}/{idx:010d}",
                        "frame": idx,
                        "split": split,
                    },
                )
            )
    problems += _frame_problems(entries, verify_images)
    return entries, _dedupe(problems)


def _frame_problems(entries: list[Entry], verify_images: bool) -> list[Problem]:
    files = sorted({f.path for e in entries for f in e.vision + e.touch if f.kind == "file"})
    if verify_images:
        return check_images(files)
    return [Problem("missing_frame", str(p)) for p in files if not p.is_file()]


def _dedupe(problems: list[Problem]) -> list[Problem]:
    seen, out = set(), []
    for p in problems:
        if (p.kind, p.path) not in seen:
            seen.add((p.kind, p.path))
            out.append(p)
    return out


PROTOCOLS = {
    "default": ("lists", "the published train/test lists (train.txt, test.txt, *_rough.txt)"),
    "random": (
        "random",
        "random split by recording directory (data.test_fraction, data.split_seed)",
    ),
}
USES_FRAME_COUNTS = True


def num_classes() -> dict[str, Any]:
    return {"material": len(MATERIALS), "hardness": 2, "roughness": 2}
