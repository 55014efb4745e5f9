"""Decoding frames: one image conversion for every input, and the optional decoders' imports.

Every frame a user gives (a folder's PNG, a real dataset's JPEG, a predict input) becomes a
``(3, H, W)`` uint8 array through :func:`image_to_frame`, so training and prediction see the same
pixels. PyAV and h5py are optional extras, imported through :func:`optional_module`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from convitac.errors import DataError


def image_to_frame(im: Image.Image, size: int | None = None) -> np.ndarray:
    """The one conversion every input goes through: any PIL mode (grayscale, RGBA, palette, 16-bit)
    to RGB, bilinear resize to ``size`` x ``size`` when given, then (3, H, W) uint8.

    16-bit images (modes ``I;16*``, and ``I`` with values above 255, as PIL opens 16-bit PNGs) are
    scaled to 8 bits (``/ 257``); PIL's own conversion would clip them to white.
    """
    rgb = to_8bit(im).convert("RGB")
    if size is not None and rgb.size != (size, size):
        rgb = rgb.resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(rgb, dtype=np.uint8).transpose(2, 0, 1).copy()


def to_8bit(im: Image.Image) -> Image.Image:
    """A 16- or 32-bit integer image as 8-bit grayscale (scaled, not clipped); others unchanged."""
    if not (im.mode.startswith("I;16") or im.mode == "I"):
        return im
    a = np.asarray(im, dtype=np.float64)
    if im.mode == "I" and a.max(initial=0) <= 255:  # 8-bit values stored as 32-bit integers
        return Image.fromarray(a.clip(0, 255).astype(np.uint8))
    return Image.fromarray((a.clip(0, 65535) / 257.0).round().astype(np.uint8))


def read_image(path: Path, size: int | None = None, where: str = "") -> np.ndarray:
    """Decode one image as (3, H, W) uint8, resized to ``size`` x ``size`` when given."""
    try:
        with Image.open(path) as im:
            return image_to_frame(im, size)
    except FileNotFoundError:
        raise DataError(f"{where}missing image file {path}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise DataError(f"{where}unreadable image {path}: {e}") from None


def optional_module(name: str, extra: str, purpose: str) -> Any:
    """Import PyAV / h5py, or say which extra to install instead of a bare ModuleNotFoundError."""
    import importlib

    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        raise DataError(
            f"{purpose} needs the {name!r} package: pip install 'convitac[{extra}]'"
        ) from None
