"""What the baselines share: ResNet trunks, the model contract and the frame handling.

Every baseline takes the same batch as ConViTac, ``vision (B, Nv, 3, H, W)`` and ``touch
(B, Nt, 3, H, W)``, normalised, and offers ``forward``, ``forward_features``, ``forward_head`` and
``cam_target_layers``. Self-supervised baselines (``SSL = True``) also offer
``ssl_loss(vision, touch, index, view)`` for pretraining and ``probe_features`` picks what their
frozen linear probe reads (``concat``, ``touch`` or ``vision``).

Trunk sizes are parameters: ``widths`` and ``layers`` of the four ResNet stages. The registered
names come in three sizes: the published one (``vt_cmc``: ResNet-18 at 64-512 channels), a
``*_micro`` one for the synthetic world on a CPU, and ``test_*`` for the test suite.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import abc
import inspect
from collections.abc import Callable, Sequence
from typing import Any

import timm
import torch
from einops import rearrange
from torch import nn

from convitac.errors import UserError
from convitac.models.weights import load_backbone_weights
from convitac.registry import MODELS

SIZES: dict[str, dict[str, Any]] = {
    # name suffix -> trunk layout. "" is the published layout (torchvision/timm ResNet-18/50).
    "": {},
    # The small sizes swap the 64-wide 7x7 stem for timm's deep 3x3 stem of width 8: at 64 px the
    # 7x7 stem alone cost about half of a micro ResNet's training step here.
    "micro": {"widths": (16, 32, 64, 128), "layers": (1, 1, 1, 1), "stem_width": 8},
    "test": {"widths": (8, 8, 16, 16), "layers": (1, 1, 1, 1), "stem_width": 8},
}


class ResNetTrunk(nn.Module):
    """A timm ResNet without its classifier: (M, 3, H, W) -> (M, C, h, w) feature map.

    ``arch`` is ``resnet18`` or ``resnet50``; ``weights`` a local torchvision/timm file, loaded
    strictly (the ``fc`` layer is dropped). Without a file the trunk is randomly initialised and
    ``weights_report`` says so.
    """

    def __init__(
        self,
        arch: str = "resnet18",
        widths: Sequence[int] | None = None,
        layers: Sequence[int] | None = None,
        weights: str | None = None,
        stem_width: int | None = None,
    ) -> None:
        super().__init__()
        kwargs: dict[str, Any] = {"num_classes": 0, "global_pool": ""}
        if stem_width is not None:  # timm's "deep" stem: three 3x3 convolutions
            kwargs.update(stem_type="deep", stem_width=stem_width)
        if widths is not None:
            kwargs["channels"] = tuple(widths)  # (the stem stays 64 wide: timm fixes it)
        if layers is not None:
            kwargs["layers"] = tuple(layers)
        net: Any = timm.create_model(arch, pretrained=False, **kwargs)
        self.net = net
        self.num_features = int(net.num_features)
        self.weights_report: dict[str, Any] = {"init": "random"}
        if weights is not None:
            self.weights_report = load_backbone_weights(self.net, weights)

    @property
    def last_stage(self) -> nn.Module:
        return self.net.layer4

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.forward_features(x)


def per_frame(trunk: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a trunk to every frame: (B, N, 3, H, W) -> (B, N, C, h, w)."""
    b = x.shape[0]
    out = trunk(rearrange(x, "b n c h w -> (b n) c h w"))
    return rearrange(out, "(b n) c h w -> b n c h w", b=b)


def mlp(dim_in: int, hidden: int, dim_out: int, dropout: float = 0.0) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(dim_in, hidden),
        nn.ReLU(inplace=True),
        nn.Dropout(dropout),
        nn.Linear(hidden, dim_out),
    )


class Baseline(nn.Module, abc.ABC):
    """The contract every baseline follows (a subclass sets ``self.head``).

    ``forward_features`` is abstract: a subclass that lacks it cannot be instantiated.
    """

    SSL = False
    head: nn.Module
    cec = None  # the engine asks every model for its CEC; baselines have none
    num_classes: int

    @abc.abstractmethod
    def forward_features(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """(B, Nv, 3, H, W), (B, Nt, 3, H, W) -> (B, D): the classifier's input."""

    def forward_head(self, x: torch.Tensor, pre_logits: bool = False) -> torch.Tensor:
        return x if pre_logits else self.head(x)

    def forward(
        self, vision: torch.Tensor, touch: torch.Tensor, tokens: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.forward_head(self.forward_features(vision, touch))

    def contrastive_tokens(self, vision: torch.Tensor, touch: torch.Tensor) -> None:
        return None

    def weights_report(self) -> dict[str, Any]:
        """Per trunk: the loaded file's path and hash, or ``{"init": "random"}``."""
        return {
            name: m.weights_report for name, m in self.named_modules() if isinstance(m, ResNetTrunk)
        }


def check_frames(x: torch.Tensor, name: str) -> None:
    if x.ndim != 5 or x.shape[2] != 3:
        raise ValueError(f"{name}: expected (B, N, 3, H, W), got {tuple(x.shape)}")


PROBE_FEATURES = ("concat", "touch", "vision")
TRUNKS = ("vision_trunk.", "touch_trunk.")  # state-dict prefixes of the two encoders


class DualEncoder(Baseline):
    """Two ResNet trunks (vision, touch) and a linear head on their pooled features.

    The shared body of the self-supervised baselines. A sequence's feature is the trunk's global
    average pool, averaged over the sequence's frames (the published models see one frame; the
    mean keeps every frame of our samples). ``probe_features`` picks the head's input: ``concat``
    (MViTac's protocol, vision then touch), ``touch`` (Touch and Go's) or ``vision``. The head is
    ``Linear(dim, num_classes)`` initialised N(0, 0.01), as Touch and Go's probe.

    Arguments every self-supervised baseline shares: the trunk layout (``arch``, ``widths``,
    ``layers``, ``stem_width``), local ``vision_weights`` / ``touch_weights``, ``probe_features``,
    and for pretraining ``pretraining`` (build the pretraining heads), ``num_samples`` (the training
    set's size), ``augment`` (the published view augmentation) and ``embed_dim``. Data-shape
    arguments the engine passes every model (``img_size``, frame counts) are accepted and unused.
    """

    SSL = True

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
        **data: Any,
    ) -> None:
        super().__init__()
        self.pretraining, self.num_samples = pretraining, num_samples
        self.augment, self.embed_dim = augment, embed_dim
        if probe_features not in PROBE_FEATURES:
            raise UserError(
                f"probe_features must be one of {PROBE_FEATURES}, got {probe_features!r}"
            )
        self.num_classes = num_classes
        self.probe_features = probe_features
        self.vision_trunk = ResNetTrunk(arch, widths, layers, vision_weights, stem_width)
        self.touch_trunk = ResNetTrunk(arch, widths, layers, touch_weights, stem_width)
        self.feat_dim = self.vision_trunk.num_features
        dim = 2 * self.feat_dim if probe_features == "concat" else self.feat_dim
        self.head = nn.Linear(dim, num_classes)
        nn.init.normal_(self.head.weight, 0.0, 0.01)
        nn.init.zeros_(self.head.bias)

    def trunk(self, modality: str) -> ResNetTrunk:
        return self.vision_trunk if modality == "vision" else self.touch_trunk

    def encode_frames(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        """(M, 3, H, W) -> (M, C) pooled features of single frames."""
        return self.trunk(modality)(x).mean((2, 3))

    def encode(self, x: torch.Tensor, modality: str) -> torch.Tensor:
        """(B, N, 3, H, W) -> (B, C): per-frame pooled features, averaged over frames."""
        check_frames(x, modality)
        return per_frame(self.trunk(modality), x).mean((1, 3, 4))

    def forward_features(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        if self.probe_features == "touch":
            return self.encode(touch, "touch")
        if self.probe_features == "vision":
            return self.encode(vision, "vision")
        return torch.cat([self.encode(vision, "vision"), self.encode(touch, "touch")], dim=1)

    def cam_target_layers(self) -> dict[str, nn.Module]:
        return {"vision": self.vision_trunk.last_stage, "touch": self.touch_trunk.last_stage}

    def encoder_state(self) -> dict[str, torch.Tensor]:
        """The trunks' weights: what a pretraining run hands to the linear probe."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(TRUNKS)}

    def add_projections(self) -> None:
        """``proj_v``, ``proj_t``: ``Linear(C, embed_dim)`` per modality (CMC's and SSVTP's heads)."""
        self.proj_v = nn.Linear(self.feat_dim, self.embed_dim)
        self.proj_t = nn.Linear(self.feat_dim, self.embed_dim)

    def project(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        view: Callable[[torch.Tensor, str], torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One augmented view of each paired frame, encoded and projected: (B, E), (B, E)."""
        zv = self.proj_v(self.encode_frames(view(vision, "vision"), "vision"))
        zt = self.proj_t(self.encode_frames(view(touch, "touch"), "touch"))
        return zv, zt

    @abc.abstractmethod
    def ssl_loss(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        index: torch.Tensor,
        view: Callable[[torch.Tensor, str], torch.Tensor],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Pretraining loss on paired frames (B, 3, H, W) in [0, 1]; ``view`` augments+normalises."""


DATA_ARGUMENTS = ("img_size", "vision_frames", "touch_frames")  # passed to every model


def accepted_arguments(factory: Callable[..., nn.Module]) -> set[str]:
    """The named keyword arguments a baseline class takes, over its ``__init__`` chain."""
    names: set[str] = set()
    for klass in getattr(factory, "__mro__", (factory,)):
        init = klass.__dict__.get("__init__") if isinstance(klass, type) else klass
        if init is None or klass is nn.Module or klass is object:
            continue
        for p in inspect.signature(init).parameters.values():
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self":
                names.add(p.name)
    return names


def check_arguments(factory: Callable[..., nn.Module], kwargs: dict[str, Any], name: str) -> None:
    """Refuse an argument the baseline would swallow unused (``patch_size`` for a ResNet, ...).

    The data-shape arguments the engine passes every model are accepted; anything else must be a
    named argument of the class or one of its bases.
    """
    known = accepted_arguments(factory) | set(DATA_ARGUMENTS)
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise UserError(
            f"baseline {name!r} takes no argument {', '.join(map(repr, unknown))}; "
            f"its arguments: {', '.join(sorted(known - set(DATA_ARGUMENTS)))}"
        )


def register_sizes(
    name: str,
    factory: Callable[..., nn.Module],
    micro: dict[str, Any] | None = None,
    test: dict[str, Any] | None = None,
    **published: Any,
) -> None:
    """Register ``name`` (published trunk), ``name_micro`` and ``test_name``.

    ``micro`` and ``test`` add size-specific keyword arguments (a smaller MLP, ...).
    """
    extra = {"": {}, "micro": micro or {}, "test": test or {}}
    registered = {"": name, "micro": f"{name}_micro", "test": f"test_{name}"}

    def make(size: str) -> Callable[..., nn.Module]:
        def build(**kwargs: Any) -> nn.Module:
            check_arguments(factory, kwargs, registered[size])
            return factory(**{**published, **SIZES[size], **extra[size], **kwargs})

        build.__doc__ = factory.__doc__
        # what an untuned model of this size is built with (tune's trial 0 reads them)
        build.factory = factory  # type: ignore[attr-defined]
        build.defaults = {**published, **SIZES[size], **extra[size]}  # type: ignore[attr-defined]
        return build

    for size, registered_name in registered.items():
        MODELS.register(registered_name)(make(size))
