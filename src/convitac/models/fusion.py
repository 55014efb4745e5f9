"""Fusion of the visual and tactile token maps (the paper's ``⊕``).

Each fusion returns the fused tokens ``f^f`` (the keys and values of CEC's attention) and knows how
to pool them for the network without CEC (``pool``, ``pooled_dim``). The three are different
function classes through the whole network, with and without CEC:

``add``
    ``f^v + f^t`` (B, P, D); pooled by the token mean. The network then depends on the two
    modalities only through their sum: moving any amount from one modality's features to the
    other's leaves the output unchanged.
``concat``
    Token concatenation with a learned modality embedding, (B, 2P, D): CEC's attention sees the
    vision and touch tokens as separate keys. Without CEC the two token maps are pooled
    separately and their means concatenated on the channel axis, (B, 2D), so the modalities stay
    apart up to the head (the reference release's channel concatenation of pooled features).
``sws``
    Softmax-weighted sum with **per-channel, input-dependent** weights (after the softmax fusion
    of Wang et al., ACM MM 2020): a small network reads the pooled features of both modalities and
    gives, for every channel, a softmax over the two modalities; ``f = w^v ⊙ f^v + w^t ⊙ f^t``
    (B, P, D). Static weights (two scalars, or even one per channel) would be absorbed by the
    encoders' output projections (Eq. 1's ``L_v``, ``L_t``) and make ``sws`` a rescaled ``add``.

``FUSIONS`` is a plain dict; a new fusion subclasses :class:`Fusion` and registers there.
"""

from __future__ import annotations

import torch
from torch import nn

from convitac.errors import UserError


class Fusion(nn.Module):
    """Base: ``forward(v, t) -> (B, L, D)`` fused tokens; ``pool(fused) -> (B, pooled_dim)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    @property
    def pooled_dim(self) -> int:
        return self.dim

    def pool(self, fused: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, pooled_dim): the no-CEC network's features."""
        return fused.mean(1)


class AddFusion(Fusion):
    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, P, D), (B, P, D) -> (B, P, D)."""
        return v + t


class ConcatFusion(Fusion):
    def __init__(self, dim: int) -> None:
        super().__init__(dim)
        self.modality = nn.Parameter(torch.zeros(2, dim))  # which token came from which sensor
        nn.init.trunc_normal_(self.modality, std=0.02)

    @property
    def pooled_dim(self) -> int:
        return 2 * self.dim

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, P, D), (B, P, D) -> (B, 2P, D), vision tokens first."""
        if v.shape[1] != t.shape[1]:
            raise ValueError(
                f"concat fusion needs equal token counts, got {v.shape[1]} and {t.shape[1]}"
            )
        return torch.cat([v + self.modality[0], t + self.modality[1]], dim=1)

    def pool(self, fused: torch.Tensor) -> torch.Tensor:
        """(B, 2P, D) -> (B, 2D): each modality's token mean, concatenated on channels."""
        v, t = fused.chunk(2, dim=1)
        return torch.cat([v.mean(1), t.mean(1)], dim=-1)


class SoftmaxWeightedSum(Fusion):
    """Per-channel softmax weights over the two modalities, computed from the inputs.

    Args:
        dim: token width ``D``.
        reduction: bottleneck ratio of the weighting network (``D -> D // reduction -> 2D``).
    """

    def __init__(self, dim: int, reduction: int = 4) -> None:
        super().__init__(dim)
        hidden = max(dim // reduction, 8)
        self.gate = nn.Sequential(nn.Linear(2 * dim, hidden), nn.GELU(), nn.Linear(hidden, 2 * dim))

    def weights(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, 2, D) weights: for every sample and channel, a softmax over (vision, touch)."""
        z = self.gate(torch.cat([v.mean(1), t.mean(1)], dim=-1))  # (B, 2D)
        return z.view(-1, 2, self.dim).softmax(1)

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, P, D), (B, P, D) -> (B, P, D)."""
        w = self.weights(v, t).to(v.dtype)
        return w[:, :1] * v + w[:, 1:] * t


FUSIONS: dict[str, type[Fusion]] = {
    "add": AddFusion,
    "concat": ConcatFusion,
    "sws": SoftmaxWeightedSum,
}


def create_fusion(name: str, dim: int) -> Fusion:
    if name not in FUSIONS:
        raise UserError(f"fusion must be one of {sorted(FUSIONS)}, got {name!r}")
    return FUSIONS[name](dim)
