"""STAM: spatio-temporal attention over a tactile sequence, touch only, supervised.

Paper: G. Cao, Y. Zhou, D. Bollegala, S. Luo, "Spatio-temporal attention model for tactile
texture recognition", IROS 2020, pp. 9896-9902 (arXiv 2008.04442); the reference the ConViTac
paper cites (not lucidrains' STAM-pytorch, a video transformer of the same name). Public code:
none found.

What is built (the paper describes it at this level): a CNN per tactile frame, a spatial
attention that weights the cells of each frame's feature map, a temporal attention that weights
the frames, a linear classifier, cross-entropy end to end.

Choices where the record is silent: the CNN is a ResNet-18 trunk (``layer4`` map); spatial
attention is a 1x1 convolution to one score per cell, softmax over the cells, attended sum;
temporal attention is ``Linear(C, C/4) - tanh - Linear(C/4, 1)`` per frame, softmax over the
frames, weighted sum; dropout ``drop_rate`` before the classifier. The sequence is the sample's
``touch_frames`` GelSight frames (on Feeling of Success: GelSight A and B "during"). Vision is
accepted and ignored (touch-only, as ConViTac reports it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from einops import rearrange
from torch import nn

from convitac.errors import UserError
from convitac.models.baselines.common import Baseline, ResNetTrunk, check_frames, register_sizes


class STAM(Baseline):
    def __init__(
        self,
        num_classes: int = 2,
        arch: str = "resnet18",
        widths: Sequence[int] | None = None,
        layers: Sequence[int] | None = None,
        stem_width: int | None = None,
        touch_weights: str | None = None,
        drop_rate: float = 0.0,
        vision_weights: str | None = None,
        **data: Any,
    ) -> None:
        super().__init__()
        if vision_weights is not None:
            raise UserError("stam reads touch only: it has no vision encoder for vision_weights")
        self.num_classes = num_classes
        self.touch_trunk = ResNetTrunk(arch, widths, layers, touch_weights, stem_width)
        c = self.touch_trunk.num_features
        self.spatial = nn.Conv2d(c, 1, kernel_size=1, bias=False)  # a bias cancels in the softmax
        self.temporal = nn.Sequential(
            nn.Linear(c, max(1, c // 4)), nn.Tanh(), nn.Linear(max(1, c // 4), 1, bias=False)
        )
        self.head = nn.Sequential(nn.Dropout(drop_rate), nn.Linear(c, num_classes))

    def attend(self, touch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, N, 3, H, W) -> features (B, C), spatial weights (B, N, h*w), temporal (B, N)."""
        check_frames(touch, "touch")
        b = touch.shape[0]
        maps = self.touch_trunk(rearrange(touch, "b n c h w -> (b n) c h w"))  # (BN, C, h, w)
        spatial = self.spatial(maps).flatten(1).softmax(-1)  # (BN, h*w)
        frames = torch.einsum("mcp,mp->mc", maps.flatten(2), spatial)  # (BN, C)
        frames = rearrange(frames, "(b n) c -> b n c", b=b)
        temporal = self.temporal(frames).squeeze(-1).softmax(-1)  # (B, N)
        feats = torch.einsum("bnc,bn->bc", frames, temporal)
        return feats, rearrange(spatial, "(b n) p -> b n p", b=b), temporal

    def forward_features(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        return self.attend(touch)[0]

    def cam_target_layers(self) -> dict[str, nn.Module]:
        return {"touch": self.touch_trunk.last_stage}


register_sizes("stam", STAM)
