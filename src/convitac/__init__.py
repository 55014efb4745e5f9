"""convitac: visual-tactile representation learning (ConViTac and friends).

Public API::

    import convitac
    model = convitac.create_model("test_convitac", num_classes=8)
    splits = convitac.create_dataset(dataset="synthetic", image_size=32)
    model = convitac.load_model("runs/train/export")      # model.safetensors + config.json
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before timm is imported anywhere: never download

from typing import Any

from convitac.version import __version__

__all__ = [
    "Predictor",
    "__version__",
    "create_contrastive_encoder",
    "create_dataset",
    "create_model",
    "list_datasets",
    "list_encoders",
    "list_models",
    "load_model",
    "load_touch_encoder",
]


def create_model(name: str, **kwargs: Any) -> Any:
    """Build a registered model by name (see :func:`list_models`)."""
    from convitac.models import create_model as _create

    return _create(name, **kwargs)


def create_contrastive_encoder(name: str, **kwargs: Any) -> Any:
    """Build a registered contrastive encoder by name (see :func:`list_encoders`)."""
    from convitac.models import create_contrastive_encoder as _create

    return _create(name, **kwargs)


def create_dataset(cfg: Any = None, **overrides: Any) -> dict[str, Any]:
    """Build the dataset splits a config describes; ``data.*`` keys may be given directly."""
    from convitac.data import create_dataset as _create

    return _create(cfg, **overrides)


def list_models(pattern: str = "*") -> list[str]:
    import convitac.models  # noqa: F401  (registration)
    from convitac.registry import MODELS

    return MODELS.names(pattern)


def list_encoders(pattern: str = "*") -> list[str]:
    import convitac.models  # noqa: F401
    from convitac.registry import ENCODERS

    return ENCODERS.names(pattern)


def list_datasets(pattern: str = "*") -> list[str]:
    from convitac.data import _ensure_real_datasets
    from convitac.registry import DATASETS

    _ensure_real_datasets()
    return DATASETS.names(pattern)


def load_model(path: str | os.PathLike[str]) -> Any:
    """Load an exported model directory (``model.safetensors`` + ``config.json``) or checkpoint."""
    from convitac.engine.checkpoint import load_model as _load

    return _load(path)


def load_touch_encoder(path: str | os.PathLike[str], format: str = "auto") -> Any:
    """A tactile foundation encoder (Sparsh, T3, TVL, timm) from a local file, loaded strictly;
    its ``forward`` takes the layout's own input and returns its own output."""
    from convitac.models.tactile import load_touch_encoder as _load

    return _load(path, format)


def __getattr__(name: str) -> Any:
    """``convitac.Predictor`` is imported on first use (it pulls in torch and the models)."""
    if name == "Predictor":
        from convitac.deploy.predict import Predictor

        return Predictor
    raise AttributeError(f"module 'convitac' has no attribute {name!r}")
