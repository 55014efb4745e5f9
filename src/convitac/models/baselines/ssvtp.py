"""SSVTP: self-supervised visuo-tactile pretraining with a cross-modal InfoNCE, then a probe.

Paper: J. Kerr, H. Huang, A. Wilcox, R. Hoque, J. Ichnowski, R. Calandra, K. Goldberg,
"Self-Supervised Visuo-Tactile Pretraining to Locate and Follow Garment Features", arXiv
2209.13042 (2022; RSS 2023). Public code: none found for training (the data is redistributed in
``Max-Fu/tvl``); this follows how MViTac re-ran it.

What is built: two ResNet-18s, a linear projection to ``embed_dim`` 128 per modality, and the
symmetric CLIP-style InfoNCE over in-batch pairs (vision->touch and touch->vision, averaged),
``temperature`` 0.07; no momentum encoder, no queue, no intra-modal term.

Choices where the record is silent: ResNet-18 and a linear (CLIP-like) projection; the same
augmentation as our MViTac (random resized crop 0.2-1, flip, grayscale p=0.2); the probe on
``concat(vision, touch)``, MViTac's protocol. Random initialisation unless a local file is given
(the paper's ImageNet initialisation is ``--model.kwargs "{vision_weights: F, touch_weights: F}"``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from convitac.losses.contrastive import symmetric_info_nce
from convitac.models.baselines.common import DualEncoder, register_sizes


class SSVTP(DualEncoder):
    def __init__(
        self,
        num_classes: int = 2,
        arch: str = "resnet18",
        widths: Sequence[int] | None = None,
        layers: Sequence[int] | None = None,
        stem_width: int | None = None,
        vision_weights: str | None = None,
        touch_weights: str | None = None,
        probe_features: str = "concat",
        pretraining: bool = False,
        num_samples: int = 0,
        augment: bool = True,
        embed_dim: int = 128,
        temperature: float = 0.07,
        **data: Any,
    ) -> None:
        super().__init__(
            num_classes,
            arch,
            widths,
            layers,
            vision_weights,
            touch_weights,
            probe_features,
            stem_width,
        )
        self.augment = augment  # the published view augmentation during pretraining
        self.pretraining, self.temperature = pretraining, temperature
        if pretraining:
            self.proj_v = nn.Linear(self.feat_dim, embed_dim)
            self.proj_t = nn.Linear(self.feat_dim, embed_dim)

    def ssl_loss(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        index: torch.Tensor,
        view: Callable[[torch.Tensor], torch.Tensor],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        zv = self.proj_v(self.encode_frames(view(vision), "vision"))
        zt = self.proj_t(self.encode_frames(view(touch), "touch"))
        return symmetric_info_nce(zv, zt, self.temperature), {}


register_sizes("ssvtp", SSVTP)
