"""A task's labels and classes: what a dataset declares, per-split checks, selecting a task.

Classes are declared by the dataset (the synthetic world's materials, a folder's ``classes.json``
or ``<task>_name`` columns, a real dataset's published names), never inferred from the largest
label seen; the names travel with every model trained on them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from convitac.config import TASKS, Config
from convitac.data.sample import BINARY_NAMES, ArrayDataset, classes_of_values  # noqa: F401
from convitac.errors import UserError


def task_labels(ds: Any, task: str) -> np.ndarray:
    if isinstance(ds, ArrayDataset):
        return np.asarray(ds.labels[task])
    return np.array([ds[i]["labels"][task] for i in range(len(ds))])


def declared_classes(cfg: Config) -> dict[str, int]:
    """Class counts a dataset defines, whatever subset of classes a split happens to contain."""
    return {t: len(names) for t, names in declared_names(cfg).items()}


def declared_names(cfg: Config) -> dict[str, list[str]]:
    """Each task's class names, in label order, as the dataset defines them."""
    if cfg.data.dataset == "synthetic":
        from convitac.data import world_from_config

        materials = list(world_from_config(cfg.data, cfg.synthetic).materials.names)
        return {"material": materials, **BINARY_NAMES}
    if cfg.data.dataset == "folder":
        from convitac.data.formats.folder import FolderDataset

        if not cfg.data.root:
            return {}
        return FolderDataset.declared_classes(cfg.data.root)
    from convitac.data.real import LOADERS

    loader = LOADERS.get(cfg.data.dataset)
    if loader is None:
        return {}
    if hasattr(loader, "class_names"):  # the loader's labels declare them (LeRobot)
        return dict(loader.class_names(cfg.data))
    counts = dict(loader.num_classes())
    names: dict[str, list[str]] = {}
    for t, n in counts.items():
        if t in BINARY_NAMES and n == 2:
            names[t] = list(BINARY_NAMES[t])
        elif t == "material" and cfg.data.dataset in ("touch_and_go", "objectfolder_real"):
            import importlib

            names[t] = list(
                importlib.import_module(f"convitac.data.real.{cfg.data.dataset}").MATERIALS
            )
        else:
            names[t] = [f"{t}_{i}" for i in range(n)]
        if len(names[t]) != n:
            names[t] = [f"{t}_{i}" for i in range(n)]
    return names


def touch_streams(data: Any) -> int:
    """How many tactile streams a sample's touch sequence concatenates (``data.touch_frames``
    each): two for a LeRobot dataset read with two ``data.touch_key`` keys, else one."""
    if data.dataset == "lerobot" and data.touch_key:
        return max(1, len([k for k in str(data.touch_key).split(",") if k.strip()]))
    return 1


def class_names(declared: dict[str, list[str]], task: str, num_classes: int) -> list[str]:
    """Names of a task's classes as the dataset declares them (``declared_names``; they travel
    with the model), or ``task_i`` where it declares none."""
    names = declared.get(task)
    if names is None or len(names) != num_classes:
        names = [f"{task}_{i}" for i in range(num_classes)]
    return names


def warn_missing_classes(
    splits: dict[str, Any], task: str, names: list[str], say: Any = print
) -> dict[str, list[str]]:
    """Warn, per split, about classes with no sample (their accuracy would read 0 silently).

    ``splits`` maps a split's name to its dataset or to its label array.
    """
    absent: dict[str, list[str]] = {}
    for split, ds in splits.items():
        y = ds if isinstance(ds, np.ndarray) else task_labels(ds, task)
        counts = np.bincount(y[y >= 0], minlength=len(names))
        missing = [names[i] for i in range(len(names)) if counts[i] == 0]
        if missing:
            absent[split] = missing
            say(
                f"warning: {split} split ({len(y)} samples) has no {task} sample of "
                f"{len(missing)} class(es): {', '.join(missing)}; per-class counts "
                + ", ".join(f"{n} {int(c)}" for n, c in zip(names, counts, strict=False))
            )
    return absent


def select_task(
    splits: dict[str, Any], task: str, dataset: str, declared: int = 0, say: Any = print
) -> tuple[dict[str, Any], int]:
    """Keep samples that have a label for ``task``; returns the splits and the class count.

    The count is the dataset's ``declared`` one (a label beyond it is an error); with none
    declared, the largest label + 1. Samples left out for want of a label are counted per split
    through ``say``.
    """
    if task not in TASKS:
        raise UserError(f"data.task must be one of {TASKS}, got {task!r}")
    if "train" not in splits:
        raise UserError(f"dataset {dataset!r} has no 'train' split (splits: {sorted(splits)})")
    out, top = {}, -1
    for name, ds in splits.items():
        y = task_labels(ds, task)
        keep = np.flatnonzero(y >= 0)
        if len(keep) == 0:
            if name == "train":
                raise UserError(
                    f"dataset {dataset!r} has no {task!r} labels; choose another data.task"
                )
            say(f"note: {name} split: none of its {len(y)} samples has a {task} label; left out")
            continue
        if len(keep) < len(y):
            say(
                f"note: {name} split: {len(y) - len(keep)} of {len(y)} samples have no {task} "
                "label and are left out"
            )
        out[name] = ds if len(keep) == len(y) else ds.subset(keep)
        label = int(y[keep].max())
        if declared and label >= declared:
            raise UserError(
                f"dataset {dataset!r}, {name} split: {task} label {label} is outside the "
                f"{declared} classes the dataset declares (0..{declared - 1})"
            )
        top = max(top, label)
    return out, max(top + 1, declared, 2)


def remap_labels(ds: Any, task: str, lut: list[int]) -> Any:
    """``ds`` with its ``task`` labels mapped through ``lut`` (label ``i`` becomes ``lut[i]``)."""
    table = np.asarray(lut, dtype=np.int64)
    if isinstance(ds, ArrayDataset):
        y = np.asarray(ds.labels[task])
        labels = dict(ds.labels)
        labels[task] = np.where(y >= 0, table[np.clip(y, 0, None)], y)
        return ArrayDataset(ds.vision, ds.touch, labels, ds.meta, ds.rows)
    entries = getattr(ds, "entries", None)
    if entries is None:
        raise UserError(f"cannot map the {task} labels of a {type(ds).__name__}")
    import copy

    out = copy.copy(ds)
    out.entries = []
    for e in entries:
        e = copy.copy(e)
        label = e.labels.get(task, -1)
        e.labels = {**e.labels, task: int(table[label]) if label >= 0 else label}
        out.entries.append(e)
    return out


def labelled_subset(ds: Any, task: str, fraction: float, seed: int) -> Any:
    """The samples of a class-stratified share ``fraction`` of the objects of ``ds``.

    Per class (an object's most frequent label), ``round(fraction * objects)`` objects, at least
    one, drawn by ``seed``: every variant of a seed gets the same subset. Label efficiency is
    measured in objects because samples of one object are not independent.
    """
    if fraction >= 1.0:
        return ds
    y = task_labels(ds, task)
    objects = np.asarray([str(o) for o in ds.object_ids])
    names, inverse = np.unique(objects, return_inverse=True)
    votes = np.zeros((len(names), int(y.max()) + 1), dtype=np.int64)
    np.add.at(votes, (inverse, y), 1)
    label_of = votes.argmax(1)
    rng = np.random.default_rng(seed + 7_000_003)
    keep: list[int] = []
    for c in np.unique(label_of):
        members = np.flatnonzero(label_of == c)
        k = max(1, round(fraction * len(members)))
        keep += rng.choice(members, size=k, replace=False).tolist()
    chosen = np.isin(inverse, np.asarray(keep))
    return ds.subset(np.flatnonzero(chosen))
