"""ObjectFolder Real (Gao et al. 2023): 100 household objects of 7 materials, seen and touched.

Two layouts are read (``--data.root``), detected automatically:

* the benchmark release, ``DATA_real/``: ``vision/<obj>/<inst>.png``, ``touch/<obj>/<inst>.png``,
  ``label.json`` (object -> material) and ``split.json``
  (``{"train": [[obj, inst], ...], "val": [...], "test": [...]}``);
* the raw release, a directory of numbered object folders:
  ``<obj>/tactile_data/<trial>/0/gelsight/*.png`` with the contact's camera video (any
  ``.mp4``/``.avi``/``.mov``) or an image folder beside ``gelsight/``.

Material ids follow the documented order of :data:`MATERIALS`. ``label.json`` values may be
material names or ids in that order; ``--data.properties_csv`` (columns ``object, material,
hardness, roughness``, any may be empty) overrides it and is the only source of hard/soft and
rough/smooth labels: the release publishes none.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

from convitac.config import DataConfig
from convitac.data.formats.index import Entry, Frame, Problem, check_images
from convitac.errors import DataError, read_text

MATERIALS = ("Ceramic", "Glass", "Wood", "Plastic", "Iron", "Polycarbonate", "Steel")
VIDEO_EXT = (".mp4", ".avi", ".mov", ".mkv")
IMAGE_EXT = (".png", ".jpg", ".jpeg")


def _num(name: str) -> tuple[int, str]:
    m = re.search(r"\d+", name)
    return (int(m.group()) if m else 1 << 30, name)


def material_id(value: Any, where: str) -> int:
    if isinstance(value, dict):
        value = value.get("material", value.get("label"))
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(MATERIALS):
        return value
    if isinstance(value, str):
        names = {m.lower(): i for i, m in enumerate(MATERIALS)}
        if value.strip().lower() in names:
            return names[value.strip().lower()]
        if value.strip().isdigit() and int(value) < len(MATERIALS):
            return int(value)
    raise DataError(
        f"{where}: material {value!r} is not one of {MATERIALS} (or an id 0..{len(MATERIALS) - 1})"
    )


def read_properties(path: Path) -> dict[str, dict[str, int]]:
    """``object -> {material, hardness, roughness}`` from a user's CSV; empty cells are unknown."""
    out: dict[str, dict[str, int]] = {}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if "object" not in (reader.fieldnames or []):
            raise DataError(
                f"{path}: a properties CSV needs an 'object' column (and material, hardness, roughness)"
            )
        for n, row in enumerate(reader, start=2):
            labels = {}
            if (row.get("material") or "").strip():
                labels["material"] = material_id(row["material"], f"{path} row {n}")
            for task in ("hardness", "roughness"):
                cell = (row.get(task) or "").strip()
                if cell:
                    if cell not in ("0", "1"):
                        raise DataError(f"{path} row {n}: {task} must be 0 or 1, got {cell!r}")
                    labels[task] = int(cell)
            out[row["object"].strip()] = labels
    return out


def detect_layout(root: Path) -> str:
    if (root / "vision").is_dir() and (root / "touch").is_dir():
        return "benchmark"
    if any((d / "tactile_data").is_dir() for d in root.iterdir() if d.is_dir()):
        return "raw"
    raise DataError(
        f"{root} is neither the benchmark release (vision/ and touch/ folders) nor the raw release "
        "(numbered object folders with tactile_data/)"
    )


def index(data: DataConfig, verify_images: bool = False) -> tuple[list[Entry], list[Problem]]:
    if not data.root:
        raise DataError(
            "objectfolder_real needs data.root: DATA_real/ or the folder of numbered objects"
        )
    root = Path(data.root)
    if not root.is_dir():
        return [], [Problem("missing_folder", str(root))]
    layout = detect_layout(root)
    props = read_properties(Path(data.properties_csv)) if data.properties_csv else {}
    entries, problems = (_benchmark if layout == "benchmark" else _raw)(root, data, props)
    files = sorted({f.path for e in entries for f in e.vision + e.touch if f.kind == "file"})
    problems += (
        check_images(files)
        if verify_images
        else [Problem("missing_frame", str(p)) for p in files if not p.is_file()]
    )
    return entries, problems


def _labels(obj: str, table: dict[str, int], props: dict[str, dict[str, int]]) -> dict[str, int]:
    labels = {"material": table[obj]} if obj in table else {}
    labels.update(props.get(obj, {}))
    return labels


def _benchmark(
    root: Path, data: DataConfig, props: dict[str, dict[str, int]]
) -> tuple[list[Entry], list[Problem]]:
    problems: list[Problem] = []
    table: dict[str, int] = {}
    label_file = root / "label.json"
    if label_file.is_file():
        raw = json.loads(read_text(label_file))
        items = raw.items() if isinstance(raw, dict) else enumerate(raw)
        for obj, value in items:
            try:
                table[str(obj)] = material_id(value, f"{label_file} object {obj}")
            except DataError as e:
                problems.append(Problem("bad_label", str(label_file), str(e)))
    elif not props:
        problems.append(
            Problem(
                "missing_file", str(label_file), "no material labels (or give data.properties_csv)"
            )
        )
    split_of: dict[tuple[str, str], str] = {}
    split_file = Path(data.split_file) if data.split_file else root / "split.json"
    if split_file.is_file():
        for split, pairs in json.loads(read_text(split_file)).items():
            for pair in pairs:
                split_of[(str(pair[0]), Path(str(pair[1])).stem)] = split
    elif data.protocol == "benchmark":
        problems.append(
            Problem("missing_file", str(split_file), "the benchmark protocol needs split.json")
        )
    entries = []
    objects = sorted((d.name for d in (root / "touch").iterdir() if d.is_dir()), key=_num)
    for obj in objects:
        if obj not in table and "material" not in props.get(obj, {}):
            problems.append(
                Problem(
                    "bad_label", str(root / "touch" / obj), "object has no material in label.json"
                )
            )
        for png in sorted((root / "touch" / obj).iterdir(), key=lambda p: _num(p.stem)):
            if png.suffix.lower() not in IMAGE_EXT:
                continue
            inst = png.stem
            entries.append(
                Entry(
                    unit=obj,
                    vision=[Frame("file", root / "vision" / obj / png.name)],
                    touch=[Frame("file", png)],
                    labels=_labels(obj, table, props),
                    meta={
                        "dataset": "objectfolder_real",
                        "object_id": obj,
                        "sequence_id": f"{obj}/{inst}",
                        "frame": 0,
                        "split": split_of.get((obj, inst), ""),
                    },
                )
            )
    return entries, problems


def _raw(
    root: Path, data: DataConfig, props: dict[str, dict[str, int]]
) -> tuple[list[Entry], list[Problem]]:
    problems: list[Problem] = []
    if not props:
        problems.append(
            Problem(
                "missing_file",
                "data.properties_csv",
                "the raw release has no labels: give a per-object CSV",
            )
        )
    entries = []
    for obj_dir in sorted((d for d in root.iterdir() if d.is_dir()), key=lambda d: _num(d.name)):
        tactile = obj_dir / "tactile_data"
        if not tactile.is_dir():
            problems.append(Problem("missing_folder", str(tactile)))
            continue
        obj = obj_dir.name
        for trial in sorted(
            (t for t in tactile.iterdir() if t.is_dir()), key=lambda t: _num(t.name)
        ):
            contact = trial / "0"
            gel = contact / "gelsight"
            if not gel.is_dir():
                problems.append(Problem("missing_folder", str(gel)))
                continue
            touch_files = sorted(
                (p for p in gel.iterdir() if p.suffix.lower() in IMAGE_EXT),
                key=lambda p: _num(p.stem),
            )
            if not touch_files:
                problems.append(Problem("missing_frame", str(gel), "no GelSight images"))
                continue
            vision = _raw_vision(contact, data.vision_frames, data.frame_stride)
            if vision is None:
                problems.append(
                    Problem(
                        "missing_video",
                        str(contact),
                        "no camera video or image folder beside gelsight/",
                    )
                )
                continue
            step = data.frame_stride
            picks = [
                touch_files[max(0, len(touch_files) - 1 - (data.touch_frames - 1 - k) * step)]
                for k in range(data.touch_frames)
            ]
            entries.append(
                Entry(
                    unit=f"{obj}/{trial.name}",
                    vision=vision,
                    touch=[Frame("file", p) for p in picks],
                    labels=_labels(obj, {}, props),
                    meta={
                        "dataset": "objectfolder_real",
                        "object_id": obj,
                        "sequence_id": f"{obj}/{trial.name}",
                        "frame": 0,
                        "split": "",
                    },
                )
            )
    return entries, problems


def _raw_vision(contact: Path, n: int, stride: int) -> list[Frame] | None:
    """The last ``n`` camera frames of a contact: from a video file or an image folder."""
    videos = sorted(p for p in contact.iterdir() if p.suffix.lower() in VIDEO_EXT)
    if videos:
        return [Frame("video", videos[0], -1 - (n - 1 - k) * stride) for k in range(n)]
    for d in sorted(p for p in contact.iterdir() if p.is_dir() and p.name != "gelsight"):
        imgs = sorted(
            (p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT), key=lambda p: _num(p.stem)
        )
        if imgs:
            return [
                Frame("file", imgs[max(0, len(imgs) - 1 - (n - 1 - k) * stride)]) for k in range(n)
            ]
    return None


PROTOCOLS = {
    "default": (
        "random",
        "the paper's random 70/30 split by object (data.test_fraction, data.split_seed)",
    ),
    "benchmark": ("lists", "the benchmark release's split.json"),
}
USES_FRAME_COUNTS = True  # the raw release's sequences; the benchmark release has one frame each


def num_classes() -> dict[str, Any]:
    return {"material": len(MATERIALS), "hardness": 2, "roughness": 2}
