"""NT-Xent, the SimCLR loss, in the cross-modal form ConViTac pretrains with (Eq. 3-4).

For a batch of ``B`` (vision, touch) pairs the ``2B`` embeddings are ``z = [z_v; z_t]``; the
positive of ``i`` is ``i + B`` (its paired other modality) and vice versa. With cosine similarity
``s`` and temperature ``tau``::

    l(i, j) = -log( exp(s(z_i, z_j) / tau) / sum_{k != i} exp(s(z_i, z_k) / tau) )
    L = 1 / (2B) * sum_i l(i, pos(i))

SimCLR: Chen et al. 2020, https://arxiv.org/abs/2002.05709. With ``gather_distributed`` the
negatives come from every process (the embeddings are all-gathered with gradients), and the loss
equals the single-process loss on the concatenated global batch.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


def _gather(x: torch.Tensor) -> list[torch.Tensor]:
    """All-gather with gradients flowing back to each rank's own slice."""
    from torch.distributed.nn.functional import all_gather

    return list(all_gather(x))


class NTXentLoss(nn.Module):
    """Normalised temperature-scaled cross-entropy over ``2B`` embeddings.

    Args:
        temperature: ``tau``.
        gather_distributed: use the negatives of every process when ``torch.distributed`` runs.
    """

    def __init__(self, temperature: float = 0.1, gather_distributed: bool = False) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.temperature = temperature
        self.gather_distributed = gather_distributed

    def forward(self, z0: torch.Tensor, z1: torch.Tensor) -> torch.Tensor:
        """(B, D) vision projections, (B, D) paired touch projections -> scalar loss."""
        if z0.shape != z1.shape or z0.ndim != 2:
            raise ValueError(
                f"expected two (B, D) tensors of one shape, got {tuple(z0.shape)} and {tuple(z1.shape)}"
            )
        b = z0.shape[0]
        z0 = F.normalize(z0.float(), dim=1)
        z1 = F.normalize(z1.float(), dim=1)
        rank, world = 0, 1
        if self.gather_distributed and dist.is_available() and dist.is_initialized():
            rank, world = dist.get_rank(), dist.get_world_size()
        if world > 1:
            all0 = torch.cat(_gather(z0), 0)  # (W*B, D)
            all1 = torch.cat(_gather(z1), 0)
        else:
            all0, all1 = z0, z1
        n = all0.shape[0]
        local = torch.cat([z0, z1], 0)  # (2B, D): rows of this rank
        everyone = torch.cat([all0, all1], 0)  # (2N, D): columns, from every rank
        logits = local @ everyone.T / self.temperature  # (2B, 2N)
        offset = rank * b
        rows = torch.arange(2 * b, device=z0.device)
        own = torch.cat([rows[:b] + offset, rows[b:] - b + n + offset])  # each row's own column
        positive = torch.cat([rows[:b] + n + offset, rows[b:] - b + offset])
        logits[rows, own] = float("-inf")  # s(z_i, z_i) is left out of the denominator
        return F.cross_entropy(logits, positive)
