"""Indexed datasets: what a real dataset's loader produces before any pixel is decoded.

A loader walks the tree as downloaded and returns :class:`Entry` rows (where each frame of a
sample comes from, its labels and meta) plus :class:`Problem` rows (what is missing or broken).
Frames come from image files, video frames or HDF5 arrays (:class:`Frame`). Image files can be
read per sample (:class:`IndexedDataset`); videos and HDF5 are decoded once by
``convitac data prepare`` (:mod:`convitac.data.formats.cache`).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from convitac.config import TASKS
from convitac.data.decode import read_image
from convitac.data.sample import Sample, make_sample
from convitac.errors import DataError


@dataclass(frozen=True)
class Frame:
    """Where one frame comes from: ``kind`` is ``file``, ``video`` or ``h5``.

    ``file``: ``path`` is an image. ``video``: frame ``index`` of the video at ``path`` (negative
    counts from the end). ``h5``: dataset ``key`` of group ``group`` in the HDF5 file ``path``.
    """

    kind: str
    path: Path
    index: int = 0
    group: str = ""
    key: str = ""

    def describe(self) -> str:
        if self.kind == "video":
            return f"{self.path} frame {self.index}"
        if self.kind == "h5":
            return f"{self.path}:{self.group}/{self.key}"
        return str(self.path)


@dataclass
class Entry:
    """One sample before decoding. ``unit`` groups entries decoded together (a video, an HDF5 file)."""

    unit: str
    vision: list[Frame]
    touch: list[Frame]
    labels: dict[str, int]
    meta: dict[str, Any] = field(
        default_factory=dict
    )  # dataset, object_id, sequence_id, frame, split


@dataclass(frozen=True)
class Problem:
    """Something wrong with a tree: ``kind`` (e.g. ``missing_frame``), the ``path`` and a detail."""

    kind: str
    path: str
    detail: str = ""
    samples: int = 0  # samples it removed before any entry was made (e.g. a LeRobot episode's)

    def __str__(self) -> str:
        return f"{self.kind}: {self.path}" + (f" ({self.detail})" if self.detail else "")


def format_problems(
    problems: Sequence[Problem], dataset: str, root: str | Path, limit: int | None = None
) -> str:
    """Counts per kind, then every problem with its path (``limit`` caps the listing)."""
    counts = Counter(p.kind for p in problems)
    lines = [
        f"{dataset} at {root}: {len(problems)} problem(s): "
        + ", ".join(f"{k} {n}" for k, n in sorted(counts.items()))
    ]
    shown = problems if limit is None else problems[:limit]
    lines += [f"  {p}" for p in shown]
    if limit is not None and len(problems) > limit:
        lines.append(
            f"  ... and {len(problems) - limit} more (convitac data verify lists them all)"
        )
    return "\n".join(lines)


def drop_problematic(
    entries: list[Entry], problems: Sequence[Problem], dataset: str, root: str | Path, skip: bool
) -> list[Entry]:
    """Fail with the verify message, or (``skip``) drop every entry that touches a problem path."""
    if not problems:
        return entries
    if not skip:
        raise DataError(
            format_problems(problems, dataset, root, limit=20)
            + "\nrerun with --data.skip_missing true to skip and count them"
        )
    bad = {p.path for p in problems}
    kept = [
        e
        for e in entries
        if not any(str(f.path) in bad or f.describe() in bad for f in e.vision + e.touch)
        and e.meta.get("sequence_id") not in bad
    ]
    unindexed = sum(p.samples for p in problems)  # never became entries: counted here too
    print(
        f"{dataset}: skipped {len(entries) - len(kept) + unindexed} of "
        f"{len(entries) + unindexed} samples over {len(problems)} problem(s) (data.skip_missing)"
    )
    return kept


def check_images(paths: Iterable[Path]) -> list[Problem]:
    """Open every image once (header + decode check); missing and unreadable files are problems."""
    out = []
    for p in paths:
        if not p.is_file():
            out.append(Problem("missing_frame", str(p)))
            continue
        try:
            with Image.open(p) as im:
                im.verify()
        except (OSError, SyntaxError, ValueError) as e:
            out.append(Problem("unreadable_image", str(p), str(e)[:80]))
    return out


class IndexedDataset:
    """Samples of :class:`Entry` rows whose frames are image files, decoded per item."""

    def __init__(self, entries: list[Entry], image_size: int, dataset: str) -> None:
        self.entries = entries
        self.image_size = image_size
        self.dataset = dataset
        kinds = {f.kind for e in entries for f in e.vision + e.touch}
        if kinds - {"file"}:
            raise DataError(
                f"{dataset}: these frames are inside {sorted(kinds - {'file'})} files; decode them once with "
                f"`convitac data prepare --dataset {dataset} --root ROOT --out CACHE`, then train with --data.cache CACHE"
            )

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> Sample:
        e = self.entries[i]
        where = f"{self.dataset} sample {e.meta.get('sequence_id', i)}: "
        v = np.stack([read_image(f.path, self.image_size, where) for f in e.vision])
        t = np.stack([read_image(f.path, self.image_size, where) for f in e.touch])
        meta: dict[str, Any] = {
            k: e.meta[k] for k in ("dataset", "object_id", "sequence_id", "frame") if k in e.meta
        }
        return make_sample(torch.from_numpy(v), torch.from_numpy(t), e.labels, meta)

    @property
    def object_ids(self) -> list[str]:
        return [str(e.meta["object_id"]) for e in self.entries]

    def subset(self, idx: Sequence[int]) -> IndexedDataset:
        out = IndexedDataset.__new__(IndexedDataset)
        out.entries = [self.entries[int(i)] for i in idx]
        out.image_size, out.dataset = self.image_size, self.dataset
        return out


def labels_array(entries: Sequence[Entry]) -> dict[str, np.ndarray]:
    return {t: np.array([e.labels.get(t, -1) for e in entries], dtype=np.int64) for t in TASKS}


def group_units(entries: Sequence[Entry]) -> dict[str, list[int]]:
    units: dict[str, list[int]] = defaultdict(list)
    for i, e in enumerate(entries):
        units[e.unit].append(i)
    return dict(units)
