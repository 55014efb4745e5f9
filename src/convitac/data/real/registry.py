"""The real datasets and LeRobot datasets behind one registry entry each: index, verify, split
protocols, cache.

Every loader module (:mod:`~convitac.data.real.touch_and_go`,
:mod:`~convitac.data.real.objectfolder_real`, :mod:`~convitac.data.real.feeling_of_success`,
:mod:`~convitac.data.formats.lerobot`) provides ``index(data, verify_images)`` and ``PROTOCOLS``
(optionally ``CACHE_KEYS``, the config fields a cache must match, and ``class_names(data)``); this
module turns them into splits, the same way for all of them.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

from convitac.config import DataConfig, SyntheticConfig
from convitac.data.decode import optional_module
from convitac.data.formats import lerobot
from convitac.data.formats.cache import decode_in_memory, load_cache, prepare_cache
from convitac.data.formats.index import (
    Entry,
    IndexedDataset,
    Problem,
    drop_problematic,
    format_problems,
)
from convitac.data.real import feeling_of_success, objectfolder_real, touch_and_go
from convitac.data.splits import carve_val, split_by_group, split_by_lists
from convitac.errors import DataError, UserError
from convitac.registry import DATASETS

LOADERS: dict[str, ModuleType] = {
    "touch_and_go": touch_and_go,
    "objectfolder_real": objectfolder_real,
    "feeling_of_success": feeling_of_success,
    "lerobot": lerobot,
}


def _loader(name: str) -> ModuleType:
    if name not in LOADERS:
        raise UserError(f"dataset must be one of {sorted(LOADERS)} here, got {name!r}")
    return LOADERS[name]


def cache_expectations(name: str, data: DataConfig) -> dict[str, Any]:
    expect: dict[str, Any] = {"image_size": data.image_size, "frame_stride": data.frame_stride}
    if getattr(_loader(name), "USES_FRAME_COUNTS", False):
        expect["asked_frames"] = [data.vision_frames, data.touch_frames]  # (Nv, Nt) from the config
    for key in getattr(_loader(name), "CACHE_KEYS", ()):  # what else decides a loader's samples
        expect[key] = getattr(data, key)
    return expect


def verify(name: str, data: DataConfig) -> tuple[list[Entry], list[Problem]]:
    """Every problem of the tree: index problems, unreadable images and short or broken videos."""
    entries, problems = _loader(name).index(data, verify_images=True)
    return entries, problems + check_videos(entries)


def check_videos(entries: list[Entry]) -> list[Problem]:
    """Open each referenced video once; frames listed beyond its end are problems."""
    need: dict[Path, int] = {}
    for e in entries:
        for f in e.vision + e.touch:
            if f.kind == "video":
                need[f.path] = max(need.get(f.path, -1), f.index)
    if not need:
        return []
    av = optional_module("av", "video", "checking videos")

    out = []
    for path, top in sorted(need.items()):
        try:
            with av.open(str(path)) as c:
                n = c.streams.video[0].frames or sum(1 for _ in c.decode(video=0))
        except (av.error.FFmpegError, OSError, IndexError) as e:  # type: ignore[attr-defined]
            out.append(Problem("unreadable_video", str(path), str(e)[:80]))
            continue
        if top >= n:
            out.append(
                Problem("missing_frame", str(path), f"frame {top} listed, the video has {n}")
            )
    return out


def prepare(name: str, data: DataConfig, out: str | Path, progress: bool = True) -> Path:
    """``convitac data prepare``: index the tree, then decode every sample once into ``out``."""
    entries, problems = _loader(name).index(data)
    entries = drop_problematic(entries, problems, name, data.root or "", data.skip_missing)
    params = {k: v for k, v in cache_expectations(name, data).items() if k != "image_size"}
    loader = _loader(name)
    names = dict(loader.class_names(data)) if hasattr(loader, "class_names") else None
    return prepare_cache(
        entries, out, name, data.root or "", data.image_size, params, progress, names
    )


def splits_for(name: str, data: DataConfig) -> dict[str, Any]:
    """Build the splits of a real dataset from its cache (``data.cache``) or its tree."""
    loader = _loader(name)
    if data.protocol not in loader.PROTOCOLS:
        raise UserError(f"{name} protocols are {sorted(loader.PROTOCOLS)}, got {data.protocol!r}")
    if data.cache:
        ds: Any
        ds, published = load_cache(data.cache, name, cache_expectations(name, data))
    else:
        entries, problems = loader.index(data)
        entries = drop_problematic(entries, problems, name, data.root or "", data.skip_missing)
        if not entries:
            raise DataError(f"{name} at {data.root}: no samples")
        if all(f.kind == "file" for e in entries for f in e.vision + e.touch):
            ds = IndexedDataset(entries, data.image_size, name)
        else:  # frames inside videos or HDF5 files: decoded once, here, when they fit in memory
            ds = decode_in_memory(entries, data.image_size, name, data.root or "")
        published = [e.meta.get("split", "") for e in entries]
    kind = loader.PROTOCOLS[data.protocol][0]
    idx: dict[str, Any]
    groups = ds.object_ids
    if kind == "lists":
        names = sorted({s for s in published if s})
        if not names:
            raise DataError(
                f"{name}: protocol {data.protocol!r} needs the published split files, and none assigned a split"
            )
        idx = {n: [i for i, s in enumerate(published) if s == n] for n in names}
    elif kind == "objects":
        if not data.split_file:
            raise UserError(
                f"{name} protocol {data.protocol!r} needs data.split_file (JSON object lists)"
            )
        idx = split_by_lists(groups, feeling_of_success.read_object_lists(Path(data.split_file)))
    elif kind == "mvitac":
        idx = split_by_lists(groups, feeling_of_success.MVITAC_OBJECTS)
    else:
        idx = split_by_group(groups, data.test_fraction, 0.0, data.split_seed)
    # Every protocol gets a validation split carved from its training objects (data.val_fraction).
    idx = carve_val(idx, groups, data.val_fraction, data.split_seed, f"{name}/{data.protocol}")
    return {n: ds.subset(i) for n, i in idx.items() if len(i)}


def _register(name: str) -> None:
    @DATASETS.register(name)
    def factory(data: DataConfig, synthetic: SyntheticConfig) -> dict[str, Any]:
        return splits_for(name, data)


for _name in LOADERS:
    _register(_name)

__all__ = ["LOADERS", "format_problems", "prepare", "splits_for", "verify"]
