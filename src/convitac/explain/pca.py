"""A 2-D PCA of pooled features (plain SVD, no scikit-learn)."""

from __future__ import annotations

import numpy as np


def pca_2d(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(M, D)`` -> ``(M, 2)`` coordinates and the explained-variance ratio of the two axes."""
    x = np.asarray(features, dtype=np.float64)
    x = x - x.mean(0, keepdims=True)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    var = s**2
    ratio = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    return x @ vt[:2].T, ratio[:2]
