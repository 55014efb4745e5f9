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

from collections.abc import Callable
from typing import Any

import torch

from convitac.losses.contrastive import symmetric_info_nce
from convitac.models.baselines.common import DualEncoder, register_sizes


class SSVTP(DualEncoder):
    def __init__(self, temperature: float = 0.07, **common: Any) -> None:
        super().__init__(**common)
        self.temperature = temperature
        if self.pretraining:
            self.add_projections()

    def ssl_loss(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        index: torch.Tensor,
        view: Callable[[torch.Tensor, str], torch.Tensor],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        return symmetric_info_nce(*self.project(vision, touch, view), self.temperature), {}


register_sizes("ssvtp", SSVTP)
