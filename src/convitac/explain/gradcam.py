"""Grad-CAM for each modality of a two-input model, with pytorch-grad-cam.

pytorch-grad-cam explains a model called on one 4-D tensor. :class:`PackedPair` is the thin
wrapper: vision ``(B, Nv, 3, H, W)`` and touch ``(B, Nt, 3, H, W)`` are packed on the channel axis
into ``(B, (Nv+Nt)*3, H, W)`` and unpacked inside. The target layers come from the model's
``cam_target_layers()``; a ViT layer's tokens ``(B*N, g*g, D)`` are turned back into a feature map
``(B*N, D, g, g)`` by :func:`vit_reshape_transform`, so the library returns one map per frame, which
is reshaped to ``(B, N, H, W)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn


def require_gradcam() -> Any:
    """``pytorch_grad_cam``, or a one-line error saying which extra to install."""
    from convitac.errors import UserError

    try:
        import pytorch_grad_cam
    except ImportError:
        raise UserError(
            "convitac explain needs pytorch-grad-cam, which this install lacks: pip install "
            "'convitac[explain]' (or pip install grad-cam)"
        ) from None
    return pytorch_grad_cam


class PackedPair(nn.Module):
    """``model(vision, touch)`` as a one-tensor model over ``(B, (Nv+Nt)*3, H, W)``."""

    def __init__(self, model: nn.Module, vision_frames: int, touch_frames: int) -> None:
        super().__init__()
        self.model = model
        self.nv, self.nt = vision_frames, touch_frames

    @staticmethod
    def pack(vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        return torch.cat([vision.flatten(1, 2), touch.flatten(1, 2)], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        v = x[:, : 3 * self.nv].reshape(b, self.nv, 3, h, w)
        t = x[:, 3 * self.nv :].reshape(b, self.nt, 3, h, w)
        return self.model(v, t)


def vit_reshape_transform(tokens: torch.Tensor) -> torch.Tensor:
    """ViT tokens ``(M, g*g, D)`` (no prefix tokens) -> ``(M, D, g, g)``; maps pass through."""
    if tokens.ndim == 4:
        return tokens
    m, n, d = tokens.shape
    g = math.isqrt(n)
    if g * g != n:
        raise ValueError(f"cannot reshape {n} tokens to a square grid")
    return tokens.transpose(1, 2).reshape(m, d, g, g)


def modality_cams(
    model: nn.Module,
    vision: torch.Tensor,
    touch: torch.Tensor,
    target_classes: list[int] | None = None,
) -> dict[str, np.ndarray]:
    """Grad-CAM maps per modality and frame: ``{"vision": (B, Nv, H, W), "touch": (B, Nt, H, W)}``.

    Each map is non-negative and scaled to [0, 1] per frame (pytorch-grad-cam's scaling).
    ``target_classes`` default to the predicted classes. Inputs are normalised model inputs.
    """
    lib = require_gradcam()
    from pytorch_grad_cam.utils.model_targets import ClassifierOutputTarget

    packed = PackedPair(model, vision.shape[1], touch.shape[1]).eval()
    x = PackedPair.pack(vision, touch)
    if target_classes is None:
        with torch.no_grad():
            target_classes = packed(x).argmax(1).tolist()
    targets = [ClassifierOutputTarget(int(c)) for c in target_classes]
    out: dict[str, np.ndarray] = {}
    b = vision.shape[0]
    for name, layer in model.cam_target_layers().items():  # type: ignore[operator]
        n = vision.shape[1] if name == "vision" else touch.shape[1]
        with lib.GradCAM(
            model=packed, target_layers=[layer], reshape_transform=vit_reshape_transform
        ) as cam:
            maps = cam(input_tensor=x, targets=targets)  # (B*N, H, W)
        out[name] = np.asarray(maps, dtype=np.float32).reshape(b, n, *maps.shape[-2:])
    return out
