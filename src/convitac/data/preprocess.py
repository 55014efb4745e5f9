"""Sensor preprocessing that travels with a model: tactile background subtraction and per-modality
normalisation statistics.

A vision-based tactile sensor's image is mostly its own background (gel, lighting, markers); what
touches it is the difference. With ``data.background`` the touch frames become
``clip((frame - background) / 255 + 0.5, 0, 1)`` (Sparsh's form) before normalisation, the
background being the first frame of each sequence (``first``: the sensor before contact) or one
image for every sample (a file path: a per-sensor background, as DIGIT units need). With
``data.normalize dataset`` each modality is normalised with its own channel mean and standard
deviation, measured on the training split (recorded in a ``convitac data prepare`` cache when
there is one) instead of ImageNet's.

The :class:`Preprocess` module holds both as buffers and is attached to the model it was trained
with (``model.preprocess``), so its export carries them and ``predict``, ``eval`` and ``explain``
apply exactly what training did.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from convitac.data.transforms import MEAN, STD
from convitac.errors import UserError, read_text

MODES = ("none", "first", "file")


class Preprocess(nn.Module):
    """``unit(uint8, modality)`` -> [0, 1] floats (background subtracted for touch); ``norm`` ->
    normalised; calling it does both. Shapes: frames ``(..., N, 3, H, W)``."""

    def __init__(
        self,
        background: str = "none",
        image: np.ndarray | None = None,
        stats: dict[str, tuple[list[float], list[float]]] | None = None,
        stats_source: str = "imagenet",
    ) -> None:
        super().__init__()
        if background not in MODES:
            raise UserError(
                f"data.background must be none, first or an image file, got {background!r}"
            )
        self.background = background
        self.stats_source = stats_source if stats else "imagenet"
        bg = torch.as_tensor(image, dtype=torch.float32) if image is not None else torch.zeros(0)
        self.register_buffer("touch_background", bg)  # (3, H, W) uint8 values, or empty
        stats = stats or {m: (list(MEAN), list(STD)) for m in ("vision", "touch")}
        for m in ("vision", "touch"):
            mean, std = stats[m]
            self.register_buffer(f"{m}_mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer(f"{m}_std", torch.tensor(std, dtype=torch.float32))

    def describe(self) -> dict[str, Any]:
        """What an export's input spec records of it (the buffers are in its weights)."""
        return {
            "background": self.background,
            "stats": {
                m: (self.get_buffer(f"{m}_mean").tolist(), self.get_buffer(f"{m}_std").tolist())
                for m in ("vision", "touch")
            },
            "stats_source": self.stats_source,
            "background_shape": list(self.get_buffer("touch_background").shape),
        }

    @classmethod
    def from_description(cls, desc: dict[str, Any]) -> Preprocess:
        shape = desc.get("background_shape") or []
        image = np.zeros(shape, dtype=np.float32) if shape else None
        stats = {m: (list(v[0]), list(v[1])) for m, v in desc["stats"].items()}
        return cls(desc["background"], image, stats, desc.get("stats_source", "recorded"))

    def unit(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        """uint8 frames -> floats in [0, 1]; touch frames background-subtracted when asked."""
        f = x.float()
        if modality == "touch" and self.background != "none":
            if self.background == "first":
                bg = f[..., :1, :, :, :]  # each sequence's first frame
            else:
                bg = self.get_buffer("touch_background").to(f.device)
                if bg.shape[-2:] != f.shape[-2:]:
                    raise UserError(
                        f"the touch background is {tuple(bg.shape[-2:])} px, the frames "
                        f"{tuple(f.shape[-2:])} px"
                    )
            return ((f - bg) / 255.0 + 0.5).clamp_(0, 1)
        return f.div_(255.0)

    def norm(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        """[0, 1] floats -> normalised with this modality's statistics."""
        mean = self.get_buffer(f"{modality}_mean").to(x.device, x.dtype).view(3, 1, 1)
        std = self.get_buffer(f"{modality}_std").to(x.device, x.dtype).view(3, 1, 1)
        return (x - mean) / std

    def forward(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        return self.norm(self.unit(x, modality), modality)


def from_config(data: Any, train: Any) -> Preprocess:
    """The preprocessing ``data.background`` and ``data.normalize`` ask for. With ``normalize``
    ``dataset`` the statistics come from the ``data.cache`` they were stored in at ``data prepare``
    (for background ``none`` or ``first``), else they are measured on ``train``, the training split."""
    bg = str(data.background)
    mode, image = (
        ("none", None)
        if bg == "none"
        else ("first", None)
        if bg == "first"
        else ("file", read_background(bg, int(train[0]["touch"].shape[-1])))
    )
    pre = Preprocess(mode, image)
    if data.normalize == "dataset":
        stored = cache_stats(data.cache, mode) if data.cache and mode != "file" else None
        stats, source = stored or (
            dataset_stats(train, pre),
            f"training split, {len(train)} samples",
        )
        pre = Preprocess(mode, image, stats, source)
    return pre


def is_default(data: Any) -> bool:
    """ImageNet statistics and no background: the preprocessing every model has without one."""
    return str(data.background) == "none" and data.normalize == "imagenet"


def model_inputs(model: Any, x: torch.Tensor, modality: str) -> torch.Tensor:
    """uint8 frames -> what ``model`` takes: its own preprocessing, or ImageNet normalisation."""
    pre = getattr(model, "preprocess", None)
    if isinstance(pre, Preprocess):
        return pre(x, modality)
    from convitac.data.transforms import prepare

    return prepare(x)


def read_background(path: str | Path, size: int) -> np.ndarray:
    """(3, size, size) float array of a background image file (resized like every frame)."""
    from convitac.data.decode import read_image

    return read_image(Path(path), size, "data.background: ").astype(np.float32)


def dataset_stats(ds: Any, pre: Preprocess, max_samples: int = 2000) -> dict[str, Any]:
    """Per-modality channel mean and standard deviation of ``ds``'s frames after ``pre.unit``
    (at most ``max_samples`` samples, evenly spaced)."""
    n = len(ds)
    idx = np.linspace(0, n - 1, min(n, max_samples)).round().astype(np.int64)
    out: dict[str, Any] = {}
    for m in ("vision", "touch"):
        s = torch.zeros(3, dtype=torch.float64)
        s2 = torch.zeros(3, dtype=torch.float64)
        count = 0
        for i in range(0, len(idx), 64):
            batch = ds.get_batch(idx[i : i + 64]) if hasattr(ds, "get_batch") else None
            frames = (
                batch[m]
                if batch is not None
                else torch.stack([ds[int(j)][m] for j in idx[i : i + 64]])
            )
            u = pre.unit(frames, m).double()  # (B, N, 3, H, W)
            s += u.sum(dim=(0, 1, 3, 4))
            s2 += (u * u).sum(dim=(0, 1, 3, 4))
            count += u.numel() // 3
        mean = s / count
        std = (s2 / count - mean * mean).clamp(min=1e-8).sqrt()
        out[m] = (mean.tolist(), std.tolist())
    return out


STATS_FILE = "stats.json"


def write_cache_stats(out: Path, ds: Any, split: list[str]) -> dict[str, Any]:
    """Store the channel statistics of a prepared cache beside it (``stats.json``), for background
    ``none`` and ``first``, measured on the rows of its published training split (every row when it
    publishes none), so ``--data.normalize dataset`` does not read test images."""
    rows = [i for i, s in enumerate(split) if s == "train"] or list(range(len(split)))
    part = torch.utils.data.Subset(ds, rows)
    source = (
        f"cache {out}: published train split, {len(rows)} samples"
        if len(rows) < len(split)
        else (f"cache {out}: all {len(rows)} samples (no published split)")
    )
    record = {
        "source": source,
        "train_only": len(rows) < len(split),
        "modes": {m: dataset_stats(part, Preprocess(m)) for m in ("none", "first")},
    }
    tmp = out / f".{STATS_FILE}.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, out / STATS_FILE)
    return record


def cache_stats(cache: str | Path, mode: str) -> tuple[dict[str, Any], str] | None:
    """The statistics ``data prepare`` stored for background ``mode`` in ``cache``, with where they
    came from; None when it stored none (a cache from before they were recorded) or when they were
    measured on every sample (a dataset without a published split, e.g. LeRobot): the run's own
    training split is measured then, so val and test never shape the normalisation."""
    path = Path(cache) / STATS_FILE
    if not path.is_file():
        return None
    record = json.loads(read_text(path))
    if not record.get("train_only", "published train split" in str(record.get("source"))):
        return None
    stats = record["modes"].get(mode)
    return (stats, record["source"]) if stats else None
