"""Object-level splits: no object appears in two splits, so test accuracy means new objects."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from convitac.errors import UserError


def split_by_group(
    groups: Sequence[Any], test_fraction: float, val_fraction: float = 0.0, seed: int = 0
) -> dict[str, np.ndarray]:
    """Assign whole groups (objects, touch runs) to train / val / test at random.

    Args:
        groups: one group id per sample.
        test_fraction: fraction of groups held out for test (at least one group when > 0).
        val_fraction: fraction of groups for validation.
        seed: seeds the shuffle of the sorted unique group ids.

    Returns:
        ``{"train": idx, "val": idx, "test": idx}`` of sample indices (empty arrays allowed).
    """
    if not 0 <= test_fraction < 1 or not 0 <= val_fraction < 1 or test_fraction + val_fraction >= 1:
        raise UserError(
            f"test_fraction and val_fraction must be in [0, 1) with a sum below 1, "
            f"got {test_fraction} and {val_fraction}"
        )
    keys = np.asarray([str(g) for g in groups])
    unique = np.array(sorted(set(keys.tolist())))
    if len(unique) < 2 and test_fraction > 0:
        raise UserError(f"an object-level split needs at least 2 groups, got {len(unique)}")
    rng = np.random.default_rng(seed)
    order = unique[rng.permutation(len(unique))]
    n_test = max(1, round(test_fraction * len(unique))) if test_fraction > 0 else 0
    n_val = max(1, round(val_fraction * len(unique))) if val_fraction > 0 else 0
    if n_test + n_val >= len(unique):
        raise UserError(f"{len(unique)} groups are too few for test={n_test} and val={n_val}")
    test, val = set(order[:n_test]), set(order[n_test : n_test + n_val])
    which = np.array(["test" if k in test else "val" if k in val else "train" for k in keys])
    return {name: np.flatnonzero(which == name) for name in ("train", "val", "test")}


def split_by_lists(
    groups: Sequence[Any], lists: Mapping[str, Sequence[Any]]
) -> dict[str, np.ndarray]:
    """Split by explicit group lists, e.g. a published protocol's train/test object names.

    Samples whose group is in no list are left out; a group listed in two splits is an error.
    """
    owner: dict[str, str] = {}
    for split, members in lists.items():
        for m in members:
            if str(m) in owner and owner[str(m)] != split:
                raise UserError(f"group {m!r} is listed in both {owner[str(m)]!r} and {split!r}")
            owner[str(m)] = split
    keys = [str(g) for g in groups]
    return {
        s: np.array([i for i, k in enumerate(keys) if owner.get(k) == s], dtype=np.int64)
        for s in lists
    }


def carve_val(
    idx: Mapping[str, Any],
    groups: Sequence[Any],
    val_fraction: float,
    seed: int = 0,
    source: str = "dataset",
) -> dict[str, np.ndarray]:
    """Move ``val_fraction`` of the training groups to a new ``val`` split (by group).

    A protocol that already has a ``val`` split keeps it; ``val_fraction == 0`` changes nothing.
    """
    out = {k: np.asarray(v, dtype=np.int64) for k, v in idx.items()}
    if val_fraction <= 0 or len(out.get("val", [])):
        return out
    if "train" not in out or not len(out["train"]):
        raise UserError(f"{source}: no training samples to carve a validation split from")
    train = out["train"]
    train_groups = [groups[i] for i in train]
    try:
        inner = split_by_group(train_groups, val_fraction, 0.0, seed)
    except ValueError as e:
        raise UserError(
            f"{source}: cannot carve data.val_fraction={val_fraction} of the training objects "
            f"into a validation split ({e}); set data.val_fraction 0 to train without one"
        ) from None
    out["train"], out["val"] = train[inner["train"]], train[inner["test"]]
    return out
