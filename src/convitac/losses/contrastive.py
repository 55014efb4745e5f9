"""The baselines' self-supervised objectives, written from their papers' equations.

- :func:`info_nce`: InfoNCE with in-batch keys, ``-log softmax(q_i . k / tau)_i`` (van den Oord et
  al. 2018; the form SSVTP and MViTac use with L2-normalised embeddings).
- :func:`symmetric_info_nce`: the CLIP-style cross-modal loss, vision->touch plus touch->vision,
  averaged (SSVTP as MViTac re-ran it).
- :func:`mvitac_loss`: MViTac's four terms, ``L_vv + L_tt + L_vt + L_tv`` (Dave et al. 2024), each
  an InfoNCE of an online query against momentum-encoder keys of the other view.
- :class:`MemoryBankNCE`: CMC's memory-bank objective (Tian et al. 2020, Eq. 8-12), with the NCE
  criterion (a binary classifier of the positive against ``K`` noise samples drawn uniformly from
  the bank) or the softmax (InfoNCE over ``K + 1`` logits) criterion.
- :class:`DINOLoss`: DINO's self-distillation cross-entropy with a centred, sharpened teacher
  (Caron et al. 2021, Eq. 1 and the centring update of their Algorithm 1).
"""

from __future__ import annotations

import math

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


def info_nce(q: torch.Tensor, k: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Mean over ``i`` of ``-log exp(q_i.k_i/t) / sum_j exp(q_i.k_j/t)``; q, k: (B, D), any norm."""
    q, k = F.normalize(q.float(), dim=1), F.normalize(k.float(), dim=1)
    logits = q @ k.T / temperature
    return F.cross_entropy(logits, torch.arange(len(q), device=q.device))


def symmetric_info_nce(
    zv: torch.Tensor, zt: torch.Tensor, temperature: float = 0.07
) -> torch.Tensor:
    """``(InfoNCE(v -> t) + InfoNCE(t -> v)) / 2`` over in-batch pairs."""
    return 0.5 * (info_nce(zv, zt, temperature) + info_nce(zt, zv, temperature))


def mvitac_loss(
    q: dict[str, torch.Tensor], k: dict[str, torch.Tensor], temperature: float = 0.07
) -> tuple[torch.Tensor, dict[str, float]]:
    """MViTac's objective from online queries ``q`` and momentum keys ``k``.

    Both dicts hold ``intra_v``, ``intra_t`` (intra-modal heads on view 1 / view 2) and ``inter_v``,
    ``inter_t`` (inter-modal heads). Returns the sum of the four terms and each term's value.
    """
    terms = {
        "l_vv": info_nce(q["intra_v"], k["intra_v"], temperature),
        "l_tt": info_nce(q["intra_t"], k["intra_t"], temperature),
        "l_vt": info_nce(q["inter_v"], k["inter_t"], temperature),
        "l_tv": info_nce(q["inter_t"], k["inter_v"], temperature),
    }
    return sum(terms.values()), {n: float(v.detach()) for n, v in terms.items()}  # type: ignore[return-value]


class MemoryBankNCE(nn.Module):
    """CMC's two-view memory-bank loss (one bank per modality, size ``num_samples x dim``).

    For a sample ``i`` with embeddings ``z_v``, ``z_t``, the vision-anchored term scores ``z_v``
    against the touch bank at ``i`` (positive) and at ``K`` indices drawn uniformly (noise), and
    the touch-anchored term the reverse. Scores are ``exp(z . m / tau)``; for ``criterion="nce"``
    they are divided by a constant ``Z`` set on the first batch (``mean score * num_samples``), and
    with noise distribution ``P_n = 1 / num_samples`` the loss per anchor is::

        -log h(pos) - sum_k log(1 - h(neg_k)),   h(x) = x / (x + K * P_n)

    ``criterion="softmax"`` uses ``-log softmax([pos, neg_1..K] / 1)_0`` on the logits
    ``z . m / tau``. After each step ``bank[i] <- normalise(m * bank[i] + (1 - m) * z)``.
    """

    bank_v: torch.Tensor
    bank_t: torch.Tensor
    z_v: torch.Tensor
    z_t: torch.Tensor

    def __init__(
        self,
        num_samples: int,
        dim: int = 128,
        negatives: int = 16384,
        temperature: float = 0.07,
        momentum: float = 0.5,
        criterion: str = "nce",
    ) -> None:
        super().__init__()
        if criterion not in ("nce", "softmax"):
            raise ValueError(f"CMC criterion must be 'nce' or 'softmax', got {criterion!r}")
        if num_samples < 2:
            raise ValueError(f"a memory bank needs at least 2 samples, got {num_samples}")
        # K noise samples per anchor, at most the bank's other rows (CMC's 16384 assumes a bank
        # of ~90k frames; drawing more noise than there are samples only repeats rows).
        self.num_samples, self.negatives = num_samples, min(negatives, num_samples - 1)
        self.temperature, self.momentum, self.criterion = temperature, momentum, criterion
        bound = 1.0 / math.sqrt(dim / 3)  # CMC's uniform initialisation of the banks
        self.register_buffer("bank_v", torch.rand(num_samples, dim).mul_(2 * bound).sub_(bound))
        self.register_buffer("bank_t", torch.rand(num_samples, dim).mul_(2 * bound).sub_(bound))
        # Normalisation constants of the NCE criterion (<= 0: not yet estimated).
        self.register_buffer("z_v", torch.tensor(-1.0))
        self.register_buffer("z_t", torch.tensor(-1.0))

    def scores(
        self, z: torch.Tensor, bank: torch.Tensor, index: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """(B, D) anchors against bank rows ``[index, noise...]`` -> (B, 1 + K) logits ``z.m/tau``."""
        rows = torch.cat([index[:, None], noise], dim=1)  # (B, 1 + K)
        mem = bank[rows]  # (B, 1 + K, D)
        return torch.einsum("bkd,bd->bk", mem, z) / self.temperature

    def _criterion(self, logits: torch.Tensor, z_buf: torch.Tensor) -> torch.Tensor:
        if self.criterion == "softmax":
            target = torch.zeros(len(logits), dtype=torch.long, device=logits.device)
            return F.cross_entropy(logits, target)
        x = torch.exp(logits)
        if float(z_buf) <= 0:  # estimated once, on the first batch (as CMC does)
            z_buf.fill_(float(x.mean().detach()) * self.num_samples)
        x = x / z_buf
        k, pn, eps = self.negatives, 1.0 / self.num_samples, 1e-7
        log_pos = torch.log(x[:, 0] / (x[:, 0] + k * pn + eps))
        log_neg = torch.log((k * pn) / (x[:, 1:] + k * pn + eps))
        return -(log_pos + log_neg.sum(1)).mean()

    def forward(
        self, zv: torch.Tensor, zt: torch.Tensor, index: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        zv, zt = F.normalize(zv.float(), dim=1), F.normalize(zt.float(), dim=1)
        index = index.to(zv.device).long()
        noise = torch.randint(self.num_samples, (len(zv), self.negatives), device=zv.device)
        loss_v = self._criterion(self.scores(zv, self.bank_t, index, noise), self.z_t)
        loss_t = self._criterion(self.scores(zt, self.bank_v, index, noise), self.z_v)
        with torch.no_grad():
            for bank, z in ((self.bank_v, zv), (self.bank_t, zt)):
                bank[index] = F.normalize(
                    bank[index] * self.momentum + z.detach() * (1 - self.momentum), dim=1
                )
        return loss_v + loss_t, {"l_v": float(loss_v.detach()), "l_t": float(loss_t.detach())}


class DINOLoss(nn.Module):
    """DINO's loss over a student and an EMA teacher (two global views, no local crops here).

    ``H(t, s) = -sum softmax((t - c) / tau_t) * log_softmax(s / tau_s)`` for every pair of
    different views, averaged; the centre ``c`` follows the teacher's batch mean with momentum
    ``center_momentum``.
    """

    center: torch.Tensor

    def __init__(
        self,
        out_dim: int,
        student_temp: float = 0.1,
        teacher_temp: float = 0.04,
        center_momentum: float = 0.9,
    ) -> None:
        super().__init__()
        self.student_temp, self.teacher_temp = student_temp, teacher_temp
        self.center_momentum = center_momentum
        self.register_buffer("center", torch.zeros(1, out_dim))

    def forward(self, student: list[torch.Tensor], teacher: list[torch.Tensor]) -> torch.Tensor:
        t_probs = [
            F.softmax((t.float() - self.center) / self.teacher_temp, dim=-1) for t in teacher
        ]
        s_logp = [F.log_softmax(s.float() / self.student_temp, dim=-1) for s in student]
        total: torch.Tensor | float = 0.0
        n = 0
        for i, tp in enumerate(t_probs):
            for j, sl in enumerate(s_logp):
                if i == j:
                    continue
                total = total + (-(tp * sl).sum(-1)).mean()
                n += 1
        with torch.no_grad():
            batch_center = torch.cat([t.float() for t in teacher]).mean(0, keepdim=True)
            if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
                dist.all_reduce(batch_center)  # the centre of every rank's batch (DINO's own)
                batch_center /= dist.get_world_size()
            self.center.mul_(self.center_momentum).add_(batch_center * (1 - self.center_momentum))
        return total / max(n, 1)  # type: ignore[return-value]
