"""The one sample schema every data source emits, and the batch containers built from it.

A sample is a dict::

    vision: (Nv, 3, H, W) uint8   camera frames
    touch:  (Nt, 3, H, W) uint8   tactile sensor frames (GelSight, DIGIT, ...)
    labels: {task: int}           material, hardness, roughness, grasp; -1 = unknown
    meta:   {dataset, object_id, sequence_id, frame}

Batches hold ``vision (B, Nv, 3, H, W)``, ``touch (B, Nt, 3, H, W)``, ``labels {task: (B,)}`` and
``meta`` as a dict of lists.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np
import torch

from convitac.config import TASKS
from convitac.data.labels import BINARY_NAMES, UNKNOWN

__all__ = [
    "BINARY_NAMES",
    "META_KEYS",
    "UNKNOWN",
    "ArrayDataset",
    "Sample",
    "classes_of_values",
    "collate",
    "make_sample",
]
META_KEYS = ("dataset", "object_id", "sequence_id", "frame")


class Sample(TypedDict):
    vision: torch.Tensor
    touch: torch.Tensor
    labels: dict[str, int]
    meta: dict[str, Any]


def make_sample(
    vision: torch.Tensor | np.ndarray,
    touch: torch.Tensor | np.ndarray,
    labels: dict[str, int],
    meta: dict[str, Any],
) -> Sample:
    """Build a sample, checking the schema; missing labels become -1."""
    v = torch.as_tensor(vision)
    t = torch.as_tensor(touch)
    for name, x in (("vision", v), ("touch", t)):
        if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3, H, W) uint8, got {tuple(x.shape)} {x.dtype}")
    unknown = set(labels) - set(TASKS)
    if unknown:
        raise ValueError(f"unknown label keys {sorted(unknown)}; tasks are {TASKS}")
    full = {task: int(labels.get(task, UNKNOWN)) for task in TASKS}
    m = {k: meta.get(k, "") for k in META_KEYS} | {
        k: v for k, v in meta.items() if k not in META_KEYS
    }
    return Sample(vision=v, touch=t, labels=full, meta=m)


def collate(samples: Sequence[Sample]) -> dict[str, Any]:
    """Stack samples into a batch: tensors are stacked, meta becomes a dict of lists."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    return {
        "vision": torch.stack([s["vision"] for s in samples]),  # (B, Nv, 3, H, W)
        "touch": torch.stack([s["touch"] for s in samples]),  # (B, Nt, 3, H, W)
        "labels": {t: torch.tensor([s["labels"][t] for s in samples]) for t in TASKS},
        "meta": {k: [s["meta"][k] for s in samples] for k in samples[0]["meta"]},
    }


@dataclass
class ArrayDataset:
    """Samples held as whole arrays (in memory or memory-mapped): batches are one fancy index.

    Attributes:
        vision: (M0, Nv, 3, H, W) uint8, possibly a memory map shared by several subsets.
        touch: (M0, Nt, 3, H, W) uint8.
        labels: {task: (M,) int64}, one entry per sample of this dataset.
        meta: {key: list of length M}.
        rows: (M,) rows of ``vision``/``touch`` that this dataset covers (``None``: all), so that a
            split of a memory-mapped cache stays a view instead of a copy.
    """

    vision: np.ndarray
    touch: np.ndarray
    labels: dict[str, np.ndarray]
    meta: dict[str, list[Any]] = field(default_factory=dict)
    rows: np.ndarray | None = None

    def __post_init__(self) -> None:
        if len(self.touch) != len(self.vision):
            raise ValueError(
                f"vision has {len(self.vision)} samples but touch has {len(self.touch)}"
            )
        m = len(self.vision) if self.rows is None else len(self.rows)
        for task in TASKS:
            self.labels.setdefault(task, np.full(m, UNKNOWN, dtype=np.int64))
        for k, v in list(self.labels.items()) + list(self.meta.items()):
            if len(v) != m:
                raise ValueError(f"{k!r} has {len(v)} entries for {m} samples")

    def __len__(self) -> int:
        return len(self.vision) if self.rows is None else len(self.rows)

    def _row(self, idx: Any) -> Any:
        return idx if self.rows is None else self.rows[idx]

    def __getitem__(self, i: int) -> Sample:
        r = self._row(i)
        return make_sample(
            torch.from_numpy(np.array(self.vision[r])),  # a copy: memory maps are read-only
            torch.from_numpy(np.array(self.touch[r])),
            {t: int(self.labels[t][i]) for t in TASKS},
            {k: v[i] for k, v in self.meta.items()},
        )

    def get_batch(self, idx: np.ndarray) -> dict[str, Any]:
        """Batch for sorted or unsorted integer indices, without a per-sample Python loop."""
        idx = np.asarray(idx)
        r = self._row(idx)
        return {
            "vision": torch.from_numpy(np.ascontiguousarray(self.vision[r])),
            "touch": torch.from_numpy(np.ascontiguousarray(self.touch[r])),
            "labels": {t: torch.from_numpy(np.asarray(self.labels[t][idx])) for t in TASKS},
            "meta": {k: [v[i] for i in idx] for k, v in self.meta.items()},
            "index": torch.from_numpy(idx.astype(np.int64)),
        }

    def subset(self, idx: np.ndarray) -> ArrayDataset:
        idx = np.asarray(idx, dtype=np.int64)
        return ArrayDataset(
            vision=self.vision,
            touch=self.touch,
            labels={t: np.asarray(v[idx]) for t, v in self.labels.items()},
            meta={k: [v[i] for i in idx] for k, v in self.meta.items()},
            rows=self._row(idx),
        )

    def frames(self, modality: str) -> np.ndarray:
        """(M, N, 3, H, W) frames of this dataset (a copy when it is a subset)."""
        arr = getattr(self, modality)
        return arr if self.rows is None else arr[self.rows]

    @property
    def object_ids(self) -> list[Any]:
        return list(self.meta.get("object_id", range(len(self))))


def classes_of_values(task: str, values: list[str], where: str) -> list[str]:
    """The classes a column of label values declares, the one rule every format shares: class
    names (sorted) when the values are names; for integers, ``hardness``, ``roughness`` and
    ``grasp`` are binary (0 and 1, their usual names) and ``material`` has ``0..max``. A column
    that mixes names and integers, a negative integer, or a binary task's integer above 1 is a
    :class:`~convitac.errors.DataError` naming ``where`` and the value."""
    from convitac.errors import DataError

    ints = [v for v in values if v.lstrip("-").isdigit()]
    if ints and len(ints) < len(values):
        names = sorted({v for v in values if v not in ints})[:3]
        raise DataError(
            f"{where}: {task} mixes class names ({', '.join(map(repr, names))}) and integers "
            f"({', '.join(sorted(set(ints))[:3])}): give every label as a name or every one as an integer"
        )
    if not ints:
        return sorted(set(values))
    bad = [v for v in ints if int(v) < 0]
    if bad:
        raise DataError(f"{where}: {task} label {bad[0]} is negative (labels are 0..K-1)")
    top = max(int(v) for v in ints)
    if task in BINARY_NAMES:
        if top > 1:
            raise DataError(
                f"{where}: {task} is binary (0 {BINARY_NAMES[task][0]}, 1 "
                f"{BINARY_NAMES[task][1]}), got label {top}: give it as 0/1, or name more classes "
                "with --data.label_map"
            )
        return list(BINARY_NAMES[task])
    return [f"{task}_{i}" for i in range(top + 1)]
