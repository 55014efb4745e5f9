"""Batches from any dataset of the common schema, identical on every rank and resumable.

The index plan of epoch ``e`` is a permutation drawn from ``seed + e``; rank ``r`` of ``w`` takes
every ``w``-th batch-sized slice, with the tail padded by wrapping so every rank sees the same
number of batches (distributed runs cannot hang on uneven data). Resuming mid-epoch skips the
first ``start_step`` batches of the same plan.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np
import torch

from convitac.data.sample import Sample, collate
from convitac.errors import UserError


class Dataset(Protocol):
    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> Sample: ...


class BatchLoader:
    """Iterate ``dataset`` in batches of ``batch_size``.

    Args:
        dataset: anything with ``__len__``/``__getitem__``; ``get_batch(idx)`` is used when present.
        batch_size: per-rank batch size.
        shuffle: draw a new permutation each epoch (else sequential order).
        drop_last: drop the final incomplete batch (training); evaluation keeps every sample once.
        seed: base of the per-epoch permutation.
        rank, world_size: this process's share of each epoch.
        num_workers: >0 decodes samples in a torch DataLoader (for on-disk datasets).
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int,
        shuffle: bool = False,
        drop_last: bool = False,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
    ) -> None:
        if batch_size < 1:
            raise UserError(f"batch_size must be >= 1, got {batch_size}")
        if len(dataset) == 0:
            raise UserError("cannot load batches from an empty dataset")
        self.dataset = dataset
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.drop_last = drop_last and len(dataset) >= batch_size * world_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.num_workers = num_workers
        self.epoch = 0
        self.start_step = 0

    def __len__(self) -> int:
        n, step = len(self.dataset), self.batch_size * self.world_size
        return n // step if self.drop_last else math.ceil(n / step)

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        self.epoch, self.start_step = epoch, start_step

    def plan(self) -> list[np.ndarray]:
        """This rank's batches of the current epoch, as index arrays."""
        n = len(self.dataset)
        if self.shuffle:
            order = torch.randperm(
                n, generator=torch.Generator().manual_seed(self.seed + self.epoch)
            ).numpy()
        else:
            order = np.arange(n)
        total = len(self) * self.batch_size * self.world_size
        if total > n:  # pad by wrapping so every rank gets the same number of full-size slices
            order = np.resize(order, total)  # repeats the permutation cyclically
        batches = order[:total].reshape(len(self), self.world_size, self.batch_size)[:, self.rank]
        out = list(batches)
        if not self.drop_last and self.world_size == 1:
            out[-1] = out[-1][: n - (len(self) - 1) * self.batch_size]
        return out[self.start_step :]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        plan = self.plan()
        get_batch = getattr(self.dataset, "get_batch", None)
        if get_batch is not None and self.num_workers == 0:
            for idx in plan:
                yield get_batch(idx)
            return
        if get_batch is not None:  # workers read whole batches (memory-mapped slices), in order
            yield from torch.utils.data.DataLoader(
                _Batches(get_batch, plan),
                batch_size=None,
                num_workers=self.num_workers,
                prefetch_factor=2,
                persistent_workers=False,
            )
            return
        loader = torch.utils.data.DataLoader(
            _Indexed(self.dataset),
            batch_sampler=[list(map(int, b)) for b in plan],
            num_workers=self.num_workers,
            collate_fn=_collate_with_index,
        )
        yield from loader


class _Batches(torch.utils.data.Dataset):
    """Item ``j`` is the ``j``-th planned batch: one ``get_batch`` call, no per-sample Python."""

    def __init__(self, get_batch: Any, plan: list[np.ndarray]) -> None:
        self.get_batch, self.plan = get_batch, plan

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, j: int) -> dict[str, Any]:
        return self.get_batch(self.plan[j])


class _Indexed(torch.utils.data.Dataset):
    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> tuple[int, Sample]:
        return i, self.dataset[i]


def _collate_with_index(items: list[tuple[int, Sample]]) -> dict[str, Any]:
    batch = collate([s for _, s in items])
    batch["index"] = torch.tensor([i for i, _ in items])
    return batch
