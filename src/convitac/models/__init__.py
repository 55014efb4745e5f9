"""Models: every family registers itself in :data:`convitac.registry.MODELS`.

Nothing is imported here until it is used: the registry imports the family a name belongs to
when it is first asked for, and the classes below load on first access (PEP 562). So building a
ConViTac model imports neither the baselines nor timm (whose import loads torchvision and
``torch._dynamo``, seconds of every command's start; ``benchmarks/bench_startup.py``).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from convitac.registry import MODELS

if TYPE_CHECKING:
    from torch import nn

    from convitac.models.contrastive import ContrastiveEncoder, create_contrastive_encoder
    from convitac.models.convitac import ConViTac, create_convitac

__all__ = [
    "ConViTac",
    "ContrastiveEncoder",
    "create_contrastive_encoder",
    "create_convitac",
    "create_model",
    "param_mib",
]

_LAZY = {
    "ConViTac": "convitac.models.convitac",
    "create_convitac": "convitac.models.convitac",
    "ContrastiveEncoder": "convitac.models.contrastive",
    "create_contrastive_encoder": "convitac.models.contrastive",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'convitac.models' has no attribute {name!r}")


def param_mib(params: Iterable[nn.Parameter]) -> float:
    """Size of ``params`` in MiB (``numel * element_size``)."""
    return sum(p.numel() * p.element_size() for p in params) / 2**20


def create_model(name: str, **kwargs: Any) -> nn.Module:
    """Build a registered model: ``create_model("test_convitac", num_classes=4, fusion="sws")``."""
    return MODELS.create(name, **kwargs)
