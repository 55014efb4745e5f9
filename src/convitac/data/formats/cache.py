"""``convitac data prepare``: decode a dataset once into a resized uint8 cache read by memory map.

Layout of a cache directory::

    cache.json    dataset, source root, parameters, sample count, format version
    index.json    per-sample labels and meta (object id, sequence id, published split)
    vision.npy    (M, Nv, 3, S, S) uint8, memory-mapped
    touch.npy     (M, Nt, 3, S, S) uint8, memory-mapped
    done.json     decode units already written (a second run skips them)
    stats.json    channel statistics of the published train split (``--data.normalize dataset``)

A cache whose recorded source or parameters differ from what is asked is rejected.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from convitac.data.decode import optional_module, read_image
from convitac.data.formats.index import Entry, Frame, group_units, labels_array
from convitac.data.preprocess import STATS_FILE, write_cache_stats
from convitac.data.sample import ArrayDataset
from convitac.errors import DataError, read_text
from convitac.progress import progress as progress_bar

FORMAT = 1


def _resize(arr: np.ndarray, size: int, where: str) -> np.ndarray:
    """(H, W, 3) or (3, H, W) uint8 -> (3, size, size)."""
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = arr.transpose(1, 2, 0)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise DataError(f"{where}: expected an (H, W, 3) image array, got shape {arr.shape}")
    im = Image.fromarray(np.ascontiguousarray(arr.astype(np.uint8)))
    if im.size != (size, size):
        im = im.resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(im).transpose(2, 0, 1)


def decode_video(path: Path, indices: Sequence[int], size: int) -> dict[int, np.ndarray]:
    """Decode the requested frame indices (negative: from the end) of one video in a single pass."""
    av = optional_module("av", "video", "decoding videos")

    want = set(i for i in indices if i >= 0)
    need_tail = any(i < 0 for i in indices)
    out: dict[int, np.ndarray] = {}
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for n, frame in enumerate(container.decode(stream)):
                if n in want or need_tail:
                    img = _resize(frame.to_ndarray(format="rgb24"), size, str(path))
                    if n in want:
                        out[n] = img
                    if need_tail:
                        frames.append(img)
                if not need_tail and len(out) == len(want):
                    break
    except (av.error.FFmpegError, OSError) as e:  # type: ignore[attr-defined]
        raise DataError(f"unreadable video {path}: {e}") from None
    total = len(frames) if need_tail else None
    for i in indices:
        if i < 0:
            if total is None or -i > total:
                raise DataError(f"video {path} has {total} frames, frame {i} requested")
            out[i] = frames[i]
        elif i not in out:
            raise DataError(f"video {path} has no frame {i} (it ends earlier; partial download?)")
    return out


def decode_h5(
    path: Path, keys: Sequence[tuple[str, str]], size: int
) -> dict[tuple[str, str], np.ndarray]:
    h5py = optional_module("h5py", "hdf5", "reading HDF5 files")

    out = {}
    try:
        with h5py.File(path, "r") as fh:
            for group, key in keys:
                where = f"{path}:{group}/{key}"
                if group not in fh or key not in fh[group]:
                    raise DataError(f"{where}: no such dataset")
                out[(group, key)] = _resize(np.asarray(fh[group][key]), size, where)
    except OSError as e:
        raise DataError(f"unreadable HDF5 file {path}: {e}") from None
    return out


def decode_frames(frames: Sequence[Frame], size: int) -> list[np.ndarray]:
    """Decode many frames, opening each video or HDF5 file once."""
    by_video: dict[Path, list[int]] = defaultdict(list)
    by_h5: dict[Path, list[tuple[str, str]]] = defaultdict(list)
    for f in frames:
        if f.kind == "video":
            by_video[f.path].append(f.index)
        elif f.kind == "h5":
            by_h5[f.path].append((f.group, f.key))
    videos = {p: decode_video(p, idx, size) for p, idx in by_video.items()}
    h5s = {p: decode_h5(p, keys, size) for p, keys in by_h5.items()}
    out = []
    for f in frames:
        if f.kind == "file":
            out.append(read_image(f.path, size))
        elif f.kind == "video":
            out.append(videos[f.path][f.index])
        else:
            out.append(h5s[f.path][(f.group, f.key)])
    return out


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def prepare_cache(
    entries: list[Entry],
    out: str | Path,
    dataset: str,
    root: str | Path,
    image_size: int,
    params: dict[str, Any],
    progress: bool = True,
    class_names: dict[str, list[str]] | None = None,
) -> Path:
    """Decode ``entries`` into the cache at ``out``; resumable, and rejects a mismatched cache.

    ``class_names`` (each task's names in label order, where the dataset's labels declare them)
    are kept in ``cache.json``: the cache's labels are indices into them."""
    out = Path(out)
    if not entries:
        raise DataError(f"{dataset} at {root}: nothing to prepare (no samples were found)")
    nv, nt = len(entries[0].vision), len(entries[0].touch)
    header = {
        "format": FORMAT,
        "dataset": dataset,
        "root": str(Path(root).resolve()),
        "params": dict(params, image_size=image_size, vision_frames=nv, touch_frames=nt),
        "count": len(entries),
        "units": len(group_units(entries)),
        **({"class_names": class_names} if class_names else {}),
    }
    done: set[str] = set()
    if (out / "cache.json").is_file():
        old = json.loads(read_text(out / "cache.json"))
        if old != header:
            diff = {k: (old.get(k), header[k]) for k in header if old.get(k) != header[k]}
            raise DataError(
                f"cache {out} was built from other data or parameters {diff} (was, now); use another --out or delete it"
            )
        if (out / "done.json").is_file():
            done = set(json.loads(read_text(out / "done.json")))
    out.mkdir(parents=True, exist_ok=True)
    shape_v = (len(entries), nv, 3, image_size, image_size)
    shape_t = (len(entries), nt, 3, image_size, image_size)
    mode = "r+" if (out / "vision.npy").is_file() and done else "w+"
    vision = np.lib.format.open_memmap(
        out / "vision.npy", mode=mode, dtype=np.uint8, shape=shape_v if mode == "w+" else None
    )
    touch = np.lib.format.open_memmap(
        out / "touch.npy", mode=mode, dtype=np.uint8, shape=shape_t if mode == "w+" else None
    )
    if mode == "w+":
        (out / STATS_FILE).unlink(missing_ok=True)  # measured again when this build finishes
        _write_json(out / "cache.json", header)
        index = {
            "labels": {k: v.tolist() for k, v in labels_array(entries).items()},
            "meta": {
                k: [e.meta.get(k, "") for e in entries]
                for k in ("dataset", "object_id", "sequence_id", "frame", "split")
            },
        }
        _write_json(out / "index.json", index)
    units = group_units(entries)
    todo = [u for u in units if u not in done]
    bar = progress_bar(todo, desc=f"prepare {dataset}", unit="unit", disable=not progress)
    for unit in bar:
        decode_unit(entries, units[unit], image_size, vision, touch)
        vision.flush()
        touch.flush()
        done.add(unit)
        _write_json(out / "done.json", sorted(done))
    if not (out / STATS_FILE).is_file():
        ds, split = load_cache(out)
        write_cache_stats(out, ds, split)
    if progress:
        print(
            f"prepared {len(entries)} samples ({len(todo)} units decoded, {len(units) - len(todo)} already done) in {out}"
        )
    return out


def decode_unit(
    entries: Sequence[Entry], rows: Sequence[int], size: int, vision: Any, touch: Any
) -> None:
    """Decode the entries ``rows`` (one unit: their videos or files opened once) into rows of the
    ``vision`` and ``touch`` arrays."""
    nv, nt = len(entries[rows[0]].vision), len(entries[rows[0]].touch)
    frames = [f for i in rows for f in entries[i].vision + entries[i].touch]
    decoded = iter(decode_frames(frames, size))
    for i in rows:
        vision[i] = np.stack([next(decoded) for _ in range(nv)])
        touch[i] = np.stack([next(decoded) for _ in range(nt)])


MEMORY_LIMIT = 2 << 30  # bytes a dataset may take decoded in memory without a prepared cache


def decode_in_memory(
    entries: list[Entry], image_size: int, dataset: str, root: str | Path
) -> ArrayDataset:
    """Every entry decoded into memory (frames inside videos or HDF5 files, no cache), as
    ``data prepare`` would; larger than :data:`MEMORY_LIMIT` is an error that says to prepare."""
    nv, nt = len(entries[0].vision), len(entries[0].touch)
    nbytes = len(entries) * (nv + nt) * 3 * image_size * image_size
    if nbytes > MEMORY_LIMIT:
        raise DataError(
            f"{dataset} at {root}: {len(entries)} samples would take {nbytes / 2**30:.1f} GiB "
            f"decoded; decode them once with `convitac data prepare --dataset {dataset} --root "
            f"{root} --out CACHE`, then train with --data.cache CACHE"
        )
    vision = np.zeros((len(entries), nv, 3, image_size, image_size), dtype=np.uint8)
    touch = np.zeros((len(entries), nt, 3, image_size, image_size), dtype=np.uint8)
    for rows in group_units(entries).values():
        decode_unit(entries, rows, image_size, vision, touch)
    meta = {
        k: [e.meta.get(k, "") for e in entries]
        for k in ("dataset", "object_id", "sequence_id", "frame")
    }
    return ArrayDataset(vision=vision, touch=touch, labels=labels_array(entries), meta=meta)


def load_cache(
    path: str | Path, dataset: str | None = None, expect: dict[str, Any] | None = None
) -> tuple[ArrayDataset, list[str]]:
    """Open a finished cache by memory map; returns the dataset and each sample's published split."""
    path = Path(path)
    head_file = path / "cache.json"
    if not head_file.is_file():
        raise DataError(
            f"no prepared cache at {path} (expected {head_file}; run `convitac data prepare`)"
        )
    head = json.loads(read_text(head_file))
    if dataset is not None and head["dataset"] != dataset:
        raise DataError(f"cache {path} holds {head['dataset']!r}, not {dataset!r}")
    for key, value in (expect or {}).items():
        if head["params"].get(key) != value:
            raise DataError(
                f"cache {path} was prepared with {key}={head['params'].get(key)!r}, but {value!r} is asked"
            )
    done = json.loads(read_text(path / "done.json")) if (path / "done.json").is_file() else []
    index = json.loads(read_text(path / "index.json"))
    if len(done) != head["units"]:
        raise DataError(
            f"cache {path} is incomplete ({len(done)} of {head['units']} units); rerun `convitac data prepare` to finish it"
        )
    vision = np.load(path / "vision.npy", mmap_mode="r")
    touch = np.load(path / "touch.npy", mmap_mode="r")
    labels = {k: np.asarray(v, dtype=np.int64) for k, v in index["labels"].items()}
    meta = {k: v for k, v in index["meta"].items() if k != "split"}
    return ArrayDataset(vision=vision, touch=touch, labels=labels, meta=meta), list(
        index["meta"]["split"]
    )
