"""Classification heads."""

from __future__ import annotations

import torch
from torch import nn


class ClassifierHead(nn.Module):
    """LayerNorm, dropout and a linear layer: ``(B, D) -> (B, num_classes)``."""

    def __init__(self, dim: int, num_classes: int, drop_rate: float = 0.0) -> None:
        super().__init__()
        if num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        self.norm = nn.LayerNorm(dim)
        self.drop = nn.Dropout(drop_rate)
        self.fc = nn.Linear(dim, num_classes)
        self.num_classes = num_classes

    def forward(self, x: torch.Tensor, pre_logits: bool = False) -> torch.Tensor:
        x = self.drop(self.norm(x))
        return x if pre_logits else self.fc(x)
