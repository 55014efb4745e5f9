"""Calandra et al.: ResNet-50 towers for vision and touch, concatenated, an MLP, supervised.

Paper: R. Calandra, A. Owens, M. Upadhyaya, W. Yuan, J. Lin, E. H. Adelson, S. Levine, "The
Feeling of Success: Does Touch Sensing Help Predict Grasp Outcomes?", CoRL 2017 (arXiv
1710.05512). Public code: ``robertocalandra/the-feeling-of-success``,
``manu_sawyer/src/grasp_cnn/grasp_net.py`` (``make_model``), ``final_params_full.py``.

What is built: one ResNet-50 tower shared by every touch frame (their "gel" scope, shared by
GelSight A and B) and a separate one shared by every vision frame (their "im" scope, shared by
the before and during images); the pooled 2048-d features of all frames are concatenated, then
``Linear(.., hidden=4096) - ReLU - Dropout(0.5) - Linear(4096, classes)`` (their ``mlp-1``).

Choices where the record does not fit our samples: they feed the towers GelSight *difference*
images (during - before); our Feeling-of-Success loader gives GelSight A and B "during" only, so
the towers see the frames themselves (``touch_difference=True`` subtracts the first touch frame
from the others when a sample carries a "before" frame first). Their class rebalancing and crops
are not reproduced; training uses our Stage-2 schedule.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from convitac.errors import UserError
from convitac.models.baselines.common import (
    Baseline,
    ResNetTrunk,
    check_frames,
    per_frame,
    register_sizes,
)


class Calandra(Baseline):
    head: nn.Sequential

    def __init__(
        self,
        num_classes: int = 2,
        vision_frames: int = 2,
        touch_frames: int = 2,
        arch: str = "resnet50",
        widths: Sequence[int] | None = None,
        layers: Sequence[int] | None = None,
        stem_width: int | None = None,
        vision_weights: str | None = None,
        touch_weights: str | None = None,
        hidden: int = 4096,
        dropout: float = 0.5,
        touch_difference: bool = False,
        **data: Any,
    ) -> None:
        super().__init__()
        self.num_classes, self.touch_difference = num_classes, touch_difference
        self.vision_frames, self.touch_frames = vision_frames, touch_frames
        self.vision_trunk = ResNetTrunk(arch, widths, layers, vision_weights, stem_width)
        self.touch_trunk = ResNetTrunk(arch, widths, layers, touch_weights, stem_width)
        c = self.vision_trunk.num_features
        nt = touch_frames - 1 if touch_difference else touch_frames
        if nt < 1:
            raise UserError("touch_difference needs at least 2 touch frames")
        self.head = nn.Sequential(
            nn.Linear(c * (vision_frames + nt), hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, num_classes),
        )

    def forward_features(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        check_frames(vision, "vision")
        check_frames(touch, "touch")
        if vision.shape[1] != self.vision_frames or touch.shape[1] != self.touch_frames:
            raise ValueError(
                f"calandra was built for {self.vision_frames}+{self.touch_frames} frames, got "
                f"{vision.shape[1]}+{touch.shape[1]}"
            )
        if self.touch_difference:
            touch = touch[:, 1:] - touch[:, :1]
        fv = per_frame(self.vision_trunk, vision).mean((3, 4)).flatten(1)  # (B, Nv*C)
        ft = per_frame(self.touch_trunk, touch).mean((3, 4)).flatten(1)
        return torch.cat([fv, ft], dim=1)

    def forward_head(self, x: torch.Tensor, pre_logits: bool = False) -> torch.Tensor:
        if pre_logits:
            return self.head[:3](x)
        return self.head(x)

    def cam_target_layers(self) -> dict[str, nn.Module]:
        return {"vision": self.vision_trunk.last_stage, "touch": self.touch_trunk.last_stage}


register_sizes("calandra", Calandra, micro={"hidden": 512}, test={"hidden": 32}, arch="resnet50")
