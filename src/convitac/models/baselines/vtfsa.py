"""VTFSA: self-attention over every (visual cell, tactile cell) pair, supervised.

Paper: S. Cui, R. Wang, J. Wei, J. Hu, S. Wang, "Self-Attention Based Visual-Tactile Fusion
Learning for Predicting Grasp Outcomes", IEEE RA-L 5(4):5827-5834, 2020. Public code:
``cui-shaowei/VTFSA`` (``modules/vtfsa_freeze.py``, ``modules/Self_Att.py``, ``mian_D0.py``).

What is built: a ResNet-18 trunk per modality to the ``layer4`` map (7x7x512 at 224 px); the
pairwise map whose cell (i, j) concatenates visual cell i with tactile cell j (49x49x1024); a
SAGAN self-attention block over its positions (q, k: 1x1 conv to C/8, v: 1x1 conv to C,
softmax(q^T k), ``gamma * attended + x`` with gamma initialised at 0); global average pool;
``Linear(2C, head_hidden) - Linear(head_hidden, classes)`` (their supplementary table: 1024 -> 128
-> 2, no non-linearity between, kept).

Choices where the record is silent or does not fit our samples: the visual input is the last
vision frame and the tactile input is the last touch frame (``tactile_input="last"``), or the
last minus the first touch frame (``"difference"``, their Feeling-of-Success input; our loaders
give GelSight A and B "during", so the default is ``last``). Training is end to end with our
Stage-2 schedule instead of their four-phase freeze/unfreeze schedule.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from convitac.errors import UserError
from convitac.models.baselines.common import Baseline, ResNetTrunk, check_frames, register_sizes


class SelfAttention2d(nn.Module):
    """SAGAN's self-attention (Zhang et al. 2019) over the positions of a (B, C, H, W) map."""

    def __init__(self, channels: int, reduction: int = 8) -> None:
        super().__init__()
        inner = max(1, channels // reduction)
        self.q = nn.Conv2d(channels, inner, 1)
        self.k = nn.Conv2d(channels, inner, 1)
        self.v = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.q(x).flatten(2), self.k(x).flatten(2), self.v(x).flatten(2)  # (B, c, N)
        attn = torch.einsum("bci,bcj->bij", q, k).softmax(-1)  # (B, N, N): row i over positions j
        out = torch.einsum("bij,bcj->bci", attn, v).view_as(x)
        return self.gamma * out + x


class VTFSA(Baseline):
    def __init__(
        self,
        num_classes: int = 2,
        arch: str = "resnet18",
        widths: Sequence[int] | None = None,
        layers: Sequence[int] | None = None,
        stem_width: int | None = None,
        vision_weights: str | None = None,
        touch_weights: str | None = None,
        tactile_input: str = "last",
        head_hidden: int = 128,
        **data: Any,
    ) -> None:
        super().__init__()
        if tactile_input not in ("last", "difference"):
            raise UserError(f"tactile_input must be 'last' or 'difference', got {tactile_input!r}")
        self.num_classes, self.tactile_input = num_classes, tactile_input
        self.vision_trunk = ResNetTrunk(arch, widths, layers, vision_weights, stem_width)
        self.touch_trunk = ResNetTrunk(arch, widths, layers, touch_weights, stem_width)
        c = self.vision_trunk.num_features
        self.attention = SelfAttention2d(2 * c)
        self.head = nn.Sequential(
            nn.Linear(2 * c, head_hidden), nn.Linear(head_hidden, num_classes)
        )
        for layer in (self.head[0], self.head[1]):
            assert isinstance(layer, nn.Linear)
            nn.init.xavier_uniform_(layer.weight)  # their head initialisation
            nn.init.zeros_(layer.bias)

    def pair_map(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """(B, Nv, 3, H, W), (B, Nt, 3, H, W) -> (B, 2C, hw, hw): cell (i, j) = [v_i, t_j]."""
        check_frames(vision, "vision")
        check_frames(touch, "touch")
        tac = touch[:, -1] - touch[:, 0] if self.tactile_input == "difference" else touch[:, -1]
        fv = self.vision_trunk(vision[:, -1]).flatten(2)  # (B, C, P)
        ft = self.touch_trunk(tac).flatten(2)  # (B, C, P)
        p = fv.shape[-1]
        v = fv[:, :, :, None].expand(-1, -1, p, p)  # (B, C, P_v, P_t): visual cell i on axis 2
        t = ft[:, :, None, :].expand(-1, -1, p, p)  # tactile cell j on axis 3
        return torch.cat([v, t], dim=1)

    def forward_features(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        return self.attention(self.pair_map(vision, touch)).mean((2, 3))

    def cam_target_layers(self) -> dict[str, nn.Module]:
        return {"vision": self.vision_trunk.last_stage, "touch": self.touch_trunk.last_stage}


register_sizes("vtfsa", VTFSA)
