"""``convitac data verify`` for the folder format: every manifest rule, then every image once.

(The real datasets' trees are verified by their loaders, :func:`convitac.data.real.verify`.)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from convitac.data.formats.folder import FolderDataset
from convitac.data.tasks import warn_missing_classes
from convitac.errors import DataError


def verify_folder(
    root: str | Path,
    allow_duplicates: bool = False,
    say: Callable[[str], None] = print,
    allow_outside_root: bool = False,
) -> list[str]:
    """Check a folder dataset and report on it through ``say``; returns the problems found.

    Every manifest rule (columns, labels within declared classes, split names, no object in two
    splits, no duplicate rows, equal frame counts), then every image decoded once; the report
    gives samples per split, frame sizes, classes per task, per-split missing classes and a last
    line with the count of problems.
    """
    try:
        ds = FolderDataset(
            str(root), allow_duplicates=allow_duplicates, allow_outside_root=allow_outside_root
        )
    except DataError as e:
        say(f"problem: {e}")
        return [str(e)]
    problems = [] if len(ds) else [f"{ds.manifest}: no samples (a header and no rows)"]
    sizes: dict[str, set[tuple[int, ...]]] = {"vision": set(), "touch": set()}
    for i in range(len(ds)):
        try:
            s = ds[i]
        except DataError as e:
            problems.append(str(e))
            continue
        sizes["vision"].add(tuple(s["vision"].shape[-2:]))
        sizes["touch"].add(tuple(s["touch"].shape[-2:]))
    for p in problems[:20]:
        say(f"problem: {p}")
    if len(problems) > 20:
        say(f"... and {len(problems) - 20} more")
    splits = {n: [ds.rows[i] for i in idx] for n, idx in ds.splits().items()}
    say(
        f"folder at {ds.manifest}: {len(ds)} samples ("
        + ", ".join(f"{n} {len(r)}" for n, r in splits.items())
        + f"), {ds.vision_frames}+{ds.touch_frames} frames, frame sizes "
        + ", ".join(f"{m} {sorted(v)}" for m, v in sizes.items())
    )
    for task, names in ds.classes.items():
        labelled = {n: np.array([r["labels"][task] for r in rows]) for n, rows in splits.items()}
        if not any((y >= 0).any() for y in labelled.values()):
            continue
        say(f"{task}: {len(names)} classes ({', '.join(names)})")
        warn_missing_classes(labelled, task, names, say)
    say(f"{len(problems)} problem(s)" if problems else "OK, no problems")
    return problems
