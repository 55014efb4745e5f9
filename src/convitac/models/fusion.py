"""Fusion of the visual and tactile token maps (the paper's ``⊕``).

``add``: element-wise sum, ``(B, P, D)``. ``concat``: token concatenation, ``(B, 2P, D)`` (the two
maps stay separate tokens that the cross-modal attention can tell apart through a learned modality
embedding). ``sws``: softmax-weighted sum with one learned weight per modality (after Wang et al. 2020),
``(B, P, D)``.
"""

from __future__ import annotations

import torch
from torch import nn


class AddFusion(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, P, D), (B, P, D) -> (B, P, D)."""
        return v + t


class ConcatFusion(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.modality = nn.Parameter(torch.zeros(2, dim))  # which token came from which sensor
        nn.init.trunc_normal_(self.modality, std=0.02)

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, Pv, D), (B, Pt, D) -> (B, Pv + Pt, D)."""
        return torch.cat([v + self.modality[0], t + self.modality[1]], dim=1)


class SoftmaxWeightedSum(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.logits = nn.Parameter(torch.zeros(2))

    def weights(self) -> torch.Tensor:
        """(2,) modality weights, summing to one."""
        return self.logits.softmax(0)

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, P, D), (B, P, D) -> (B, P, D)."""
        w = self.weights().to(v.dtype)
        return w[0] * v + w[1] * t


FUSIONS: dict[str, type[nn.Module]] = {
    "add": AddFusion,
    "concat": ConcatFusion,
    "sws": SoftmaxWeightedSum,
}


def create_fusion(name: str, dim: int) -> nn.Module:
    if name not in FUSIONS:
        raise ValueError(f"fusion must be one of {sorted(FUSIONS)}, got {name!r}")
    return FUSIONS[name](dim)
