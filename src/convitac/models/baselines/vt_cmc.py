"""VT CMC: Touch and Go's visuo-tactile Contrastive Multiview Coding, then a frozen linear probe.

Paper: F. Yang, C. Ma, J. Zhang, J. Zhu, W. Yuan, A. Owens, "Touch and Go: Learning from
Human-Collected Vision and Touch", NeurIPS 2022 Datasets and Benchmarks (arXiv 2211.12498).
Public code: ``fredfyyang/Touch-and-Go``, folder ``Visuo-tactile contrastive learning/``
(``train_CMC_touch.py``, ``NCE/NCEAverage.py``, ``NCE/NCECriterion.py``, ``models/resnet.py``,
``LinearProbing_touch.py``), built on ``HobbitLong/CMC``.

What is built: two ResNet-18s (one per modality, random init unless a local file is given), each
followed by ``Linear(512, 128)`` and L2 normalisation; CMC's memory-bank loss
(:class:`convitac.losses.contrastive.MemoryBankNCE`) with one bank per modality,
``negatives`` = K = 16384 uniform noise samples, ``temperature`` 0.07, ``bank_momentum`` 0.5 and
``criterion`` ``nce`` (their default) or ``softmax``.

Choices where the record is silent or where we differ on purpose:
- Samples are sequences here; pretraining draws one frame pair per sample at the same relative
  time (as Stage 1 of ConViTac does), and the probe averages the per-frame features.
- The probe reads ``concat(vision, touch)`` by default: the row MViTac re-ran and ConViTac copied
  (``probe_features=touch`` is Touch and Go's own protocol).
- Augmentation: random resized crop (scale 0.2-1) and horizontal flip, batched on the device.
- K is drawn with replacement and may include the positive's own index (as the alias sampler of
  the original does), and is capped at the bank size minus one (16384 noise rows from a bank of
  a thousand samples would only repeat them).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from convitac.losses.contrastive import MemoryBankNCE
from convitac.models.baselines.common import DualEncoder, register_sizes


class VTCMC(DualEncoder):
    def __init__(
        self,
        negatives: int = 16384,
        temperature: float = 0.07,
        bank_momentum: float = 0.5,
        criterion: str = "nce",
        **common: Any,
    ) -> None:
        super().__init__(**common)
        if self.pretraining:
            self.add_projections()
            self.bank = MemoryBankNCE(
                self.num_samples, self.embed_dim, negatives, temperature, bank_momentum, criterion
            )

    def ssl_loss(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        index: torch.Tensor,
        view: Callable[[torch.Tensor, str], torch.Tensor],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        return self.bank(*self.project(vision, touch, view), index)


register_sizes("vt_cmc", VTCMC)
