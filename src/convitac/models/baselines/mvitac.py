"""MViTac: intra- and cross-modal contrastive pretraining with momentum encoders, then a probe.

Paper: V. Dave, F. Lygerakis, E. Rueckert, "Multimodal Visual-Tactile Representation Learning
through Self-Supervised Contrastive Pre-Training", ICRA 2024 (arXiv 2401.12024). Public code:
``ligerfotis/mvitac`` (``model.py``: ``MultiModalMoCo``, ``moco_contrastive_loss``;
``mvitac.ipynb``; ``evaluate.ipynb``).

What is built: per modality a ResNet-18 trunk and two heads, intra and inter, each
``Linear(C, 4C) - ReLU - Dropout(0.5) - Linear(4C, 128)`` (C = 512 gives their 2048); a momentum
copy of trunks and heads (``momentum`` 0.99). Each frame is augmented twice; the loss is the sum
of four InfoNCE terms over in-batch keys from the momentum encoder, ``temperature`` 0.07
(:func:`convitac.losses.contrastive.mvitac_loss`): vision-vision and touch-touch with the intra
heads, vision->touch and touch->vision with the inter heads. No queue.

Choices where we differ from their code on purpose (both documented in BASELINES.md as quirks):
the momentum encoder starts as an exact copy of the online one (theirs takes one EMA step from a
random init) and the EMA covers both heads (theirs leaves the key inter heads at random init).
Augmentation: random resized crop 0.2-1, flip, grayscale p=0.2 (theirs; their ``Resize(256)``
is left out, frames are already square). The probe reads ``concat(vision, touch)``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from convitac.losses.contrastive import mvitac_loss
from convitac.models.baselines.common import DualEncoder, mlp, register_sizes


class MViTac(DualEncoder):
    def __init__(
        self,
        temperature: float = 0.07,
        momentum: float = 0.99,
        head_dropout: float = 0.5,
        **common: Any,
    ) -> None:
        super().__init__(**common)
        self.temperature, self.momentum = temperature, momentum
        if self.pretraining:
            c, e = self.feat_dim, self.embed_dim
            names = ("intra_v", "intra_t", "inter_v", "inter_t")
            self.heads = nn.ModuleDict({n: mlp(c, 4 * c, e, head_dropout) for n in names})
            online = nn.ModuleDict(
                {"vision": self.vision_trunk, "touch": self.touch_trunk, "heads": self.heads}
            )
            self.key = copy.deepcopy(online)
            for p in self.key.parameters():
                p.requires_grad_(False)

    @torch.no_grad()
    def momentum_update(self) -> None:
        """``key <- m * key + (1 - m) * online`` over trunks and all four heads (buffers copied)."""
        pairs = (
            (self.vision_trunk, self.key["vision"]),
            (self.touch_trunk, self.key["touch"]),
            (self.heads, self.key["heads"]),
        )
        for online, key in pairs:
            for po, pk in zip(online.parameters(), key.parameters(), strict=True):
                pk.mul_(self.momentum).add_(po.detach(), alpha=1 - self.momentum)
            for bo, bk in zip(online.buffers(), key.buffers(), strict=True):
                bk.copy_(bo)

    def _embed(
        self, trunks: Any, heads: Any, v: torch.Tensor, t: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        fv, ft = trunks[0](v).mean((2, 3)), trunks[1](t).mean((2, 3))
        return {
            "intra_v": heads["intra_v"](fv),
            "intra_t": heads["intra_t"](ft),
            "inter_v": heads["inter_v"](fv),
            "inter_t": heads["inter_t"](ft),
        }

    def ssl_loss(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        index: torch.Tensor,
        view: Callable[[torch.Tensor, str], torch.Tensor],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        self.momentum_update()  # the EMA follows the previous optimizer step
        v1, v2 = view(vision, "vision"), view(vision, "vision")
        t1, t2 = view(touch, "touch"), view(touch, "touch")
        q = self._embed((self.vision_trunk, self.touch_trunk), self.heads, v1, t1)
        with torch.no_grad():
            k = self._embed((self.key["vision"], self.key["touch"]), self.key["heads"], v2, t2)
        return mvitac_loss(q, k, self.temperature)


register_sizes("mvitac", MViTac)
