"""How much of an explanation falls on the true contact: energy share and the pointing game."""

from __future__ import annotations

import numpy as np

from convitac.engine.modality import derangement  # noqa: F401  (re-exported for explain)


def energy_share(cam: np.ndarray, mask: np.ndarray) -> float:
    """Share of the map's total (non-negative) mass inside ``mask``; 0 for an all-zero map."""
    cam = np.clip(np.asarray(cam, dtype=np.float64), 0, None)
    total = cam.sum()
    return float(cam[np.asarray(mask, bool)].sum() / total) if total > 0 else 0.0


def pointing_hit(cam: np.ndarray, mask: np.ndarray) -> bool:
    """Whether the map's maximum lies inside ``mask`` (ties: the first maximum)."""
    idx = np.unravel_index(int(np.argmax(cam)), np.shape(cam))
    return bool(np.asarray(mask, bool)[idx])


def disc_mask(center_xy: np.ndarray, size: int, radius: float) -> np.ndarray:
    """(size, size) bool disc of ``radius`` pixels around ``(x, y)``."""
    yy, xx = np.mgrid[0:size, 0:size]
    return (xx - center_xy[0]) ** 2 + (yy - center_xy[1]) ** 2 <= radius**2


def centred_prior(cam: np.ndarray) -> np.ndarray:
    """A Gaussian at the image centre as spread out as ``cam`` (its mass's standard deviation
    about its own centroid): the score a map would get for knowing only "the contact is near the
    middle", at the map's own concentration."""
    cam = np.clip(np.asarray(cam, dtype=np.float64), 0, None)
    h, w = cam.shape
    yy, xx = np.mgrid[0:h, 0:w]
    total = cam.sum()
    if total <= 0:
        return np.ones_like(cam)
    cy, cx = (cam * yy).sum() / total, (cam * xx).sum() / total
    var = max(float((cam * ((yy - cy) ** 2 + (xx - cx) ** 2)).sum() / total / 2), 0.25)
    return np.exp(-(((yy - (h - 1) / 2) ** 2 + (xx - (w - 1) / 2) ** 2) / (2 * var)))
