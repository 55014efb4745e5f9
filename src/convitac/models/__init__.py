"""Models: every family registers itself in :data:`convitac.registry.MODELS`."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from torch import nn

from convitac.models import baselines, contrastive, convitac  # noqa: F401  (registration)
from convitac.models.contrastive import ContrastiveEncoder, create_contrastive_encoder
from convitac.models.convitac import ConViTac, create_convitac
from convitac.registry import MODELS

__all__ = [
    "ConViTac",
    "ContrastiveEncoder",
    "create_contrastive_encoder",
    "create_convitac",
    "create_model",
    "param_mib",
]


def param_mib(params: Iterable[nn.Parameter]) -> float:
    """Size of ``params`` in MiB (``numel * element_size``)."""
    return sum(p.numel() * p.element_size() for p in params) / 2**20


def create_model(name: str, **kwargs: Any) -> nn.Module:
    """Build a registered model: ``create_model("test_convitac", num_classes=4, fusion="sws")``."""
    return MODELS.create(name, **kwargs)
