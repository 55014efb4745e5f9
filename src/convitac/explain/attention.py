"""Where CEC's queries look: attention over the fused tokens, mapped back to each image grid."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@torch.no_grad()
def cec_attention_maps(
    model: nn.Module, vision: torch.Tensor, touch: torch.Tensor
) -> dict[str, np.ndarray] | None:
    """Mean attention (over heads and query tokens) on the fused tokens, per modality grid.

    Returns ``{"vision": (B, H, W), "touch": (B, H, W)}`` scaled to [0, 1] per sample, or ``None``
    for a model without CEC. With ``concat`` fusion the first half of the keys are the vision
    tokens and the second half the touch tokens; with ``add``/``sws`` every key mixes both, so the
    two maps are the same fused map.
    """
    if getattr(model, "cec", None) is None or getattr(model.cec, "cec_tokens", "") == "pooled":
        return None
    _, attn = model.forward_features(vision, touch, return_attention=True)  # type: ignore[operator]
    a = attn.float().mean((1, 2))  # (B, Lk)
    size = vision.shape[-2:]
    halves = a.chunk(2, 1) if type(model.fusion).__name__ == "ConcatFusion" else (a, a)
    out = {}
    for name, part in zip(("vision", "touch"), halves, strict=True):
        g = math.isqrt(part.shape[1])
        grid = part.reshape(-1, 1, g, g)
        up = F.interpolate(grid, size=size, mode="bilinear", align_corners=False)[:, 0]
        lo = up.flatten(1).min(1).values[:, None, None]
        hi = up.flatten(1).max(1).values[:, None, None]
        out[name] = ((up - lo) / (hi - lo).clamp(min=1e-12)).numpy()
    return out
