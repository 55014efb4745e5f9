"""The contrastive encoder ``E^c`` (Stage 1): one backbone shared by both modalities.

Trained with NT-Xent (:mod:`convitac.losses.ntxent`) so that a camera frame and the tactile frame
recorded with it map to nearby projections. In Stage 2 it is frozen and its patch tokens become
the queries of the Contrastive Embedding Conditioning (:mod:`convitac.models.cec`).

Architectures (timm's layouts): ``dino_vit`` (the ViT-S/16 layout DINO released), ``vit`` (both
built by :mod:`convitac.models.vit`, without importing timm) and ``resnet`` (a timm CNN whose last
feature map is pooled to the token grid). Initial weights come only
from an explicit local file; otherwise the backbone is randomly initialised.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from typing import Any

import torch
from einops import rearrange
from torch import nn

from convitac.errors import UserError
from convitac.models.encoders import pool_tokens
from convitac.registry import ENCODERS

ARCHS = ("dino_vit", "vit", "resnet")
TOWERS = ("shared", "separate")  # one E^c for both modalities (the paper), or one per modality


class ContrastiveEncoder(nn.Module):
    """Backbone + SimCLR projection head.

    Args:
        arch: ``dino_vit``, ``vit`` or ``resnet``.
        timm_name: the timm architecture the layout comes from.
        img_size: input frame side.
        token_grid: side of the token grid returned by :meth:`forward_tokens`.
        proj_dim: width of the NT-Xent projection.
        weights: local checkpoint file to initialise the backbone from (timm loads it).
        **timm_kwargs: layout overrides passed to ``timm.create_model`` (``depth=2``, ...).
    """

    def __init__(
        self,
        arch: str,
        timm_name: str,
        img_size: int = 64,
        token_grid: int = 4,
        proj_dim: int = 128,
        weights: str | None = None,
        towers: str = "shared",
        **timm_kwargs: Any,
    ) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise UserError(f"contrastive arch must be one of {ARCHS}, got {arch!r}")
        if towers not in TOWERS:
            raise UserError(f"contrastive towers must be one of {TOWERS}, got {towers!r}")
        self.arch = arch
        self.token_grid = token_grid
        self.towers = towers
        self.config: dict[str, Any] = dict(
            arch=arch,
            timm_name=timm_name,
            img_size=img_size,
            token_grid=token_grid,
            proj_dim=proj_dim,
            **({"towers": towers} if towers != "shared" else {}),  # a shared E^c's record as before
            **timm_kwargs,
        )
        kwargs: dict[str, Any] = dict(num_classes=0, **timm_kwargs)
        if arch != "resnet":
            # DINO's released ViT-S/16 keeps timm's class token and a 1 + 14*14 position table,
            # so a published DINO file loads strictly; our plain ViTs have no prefix token.
            kwargs.update(
                img_size=img_size, global_pool="avg", fc_norm=False, class_token=arch == "dino_vit"
            )
        backbone: Any = _create_backbone(timm_name, weights, kwargs)
        self.backbone = backbone
        self.embed_dim = int(backbone.num_features)
        self.prefix = int(getattr(backbone, "num_prefix_tokens", 0))
        if arch == "resnet":
            self.grid = max(1, img_size // 32)
        else:
            self.grid = img_size // int(backbone.patch_embed.patch_size[0])
        if token_grid > self.grid and arch != "resnet":
            raise UserError(
                f"token_grid {token_grid} exceeds the backbone's patch grid {self.grid}"
            )
        hidden = max(proj_dim, self.embed_dim)
        # SimCLR's projection head: Linear-BN-ReLU-Linear. The BatchNorm centres the batch, which
        # matters for ViTs, whose pooled features start out nearly identical across images.
        self.projector: nn.Module = _projector(self.embed_dim, hidden, proj_dim)
        # One encoder per modality (``towers="separate"``, an option; the paper's E^c is one
        # encoder for both): the touch tower is built after the shared parts, so a shared E^c's
        # initial weights are what they were.
        self.touch_backbone: nn.Module | None = None
        self.touch_projector: nn.Module | None = None
        if towers == "separate":
            self.touch_backbone = _create_backbone(timm_name, weights, kwargs)
            self.touch_projector = _projector(self.embed_dim, hidden, proj_dim)

    @property
    def num_tokens(self) -> int:
        return self.token_grid**2

    def _backbone(self, modality: str) -> Any:
        if modality not in ("vision", "touch"):
            raise ValueError(f"modality must be vision or touch, got {modality!r}")
        return self.touch_backbone if modality == "touch" and self.touch_backbone else self.backbone

    def forward_tokens(self, x: torch.Tensor, modality: str = "vision") -> torch.Tensor:
        """(M, 3, H, W) frames of ``modality`` -> (M, P, Dc) tokens on the ``token_grid`` (the
        modality picks the tower of a two-tower E^c; a shared one ignores it).

        Frames of another size than ``img_size`` (CEC's ``image_size`` option) run with the
        position embedding resampled to their grid.
        """
        backbone = self._backbone(modality)
        if self.arch == "resnet":  # (M, C, h, w) feature map
            feats = backbone.forward_features(x)
            if feats.shape[-1] < self.token_grid:
                feats = nn.functional.interpolate(feats, size=self.token_grid, mode="bilinear")
            feats = nn.functional.adaptive_avg_pool2d(feats, self.token_grid)
            return rearrange(feats, "m c h w -> m (h w) c")
        if x.shape[-1] == self.config["img_size"]:
            feats, grid = backbone.forward_features(x), self.grid
        else:
            feats, grid = self._features_at(x, backbone)
        tokens = feats[:, self.prefix :]  # (M, g*g, Dc)
        return pool_tokens(tokens, grid, self.token_grid)

    def _features_at(self, x: torch.Tensor, vit: Any) -> tuple[torch.Tensor, int]:
        """The ViT's ``forward_features`` on frames of another size: same weights, the position
        table resampled (bicubic, as timm's ``resample_abs_pos_embed``) to the frames' grid."""
        from convitac.models.vit import resample_pos_embed

        patch = int(vit.patch_embed.patch_size[0])
        if x.shape[-1] % patch or x.shape[-2] != x.shape[-1]:
            raise UserError(
                f"E^c input of {tuple(x.shape[-2:])} px is not square or not a multiple of its "
                f"{patch} px patches: choose --model.cec_image_size as a multiple of {patch}"
            )
        grid = x.shape[-1] // patch
        t = vit.patch_embed.norm(vit.patch_embed.proj(x).flatten(2).transpose(1, 2))
        pos = resample_pos_embed(vit.pos_embed, grid, self.prefix)
        if self.prefix:
            t = torch.cat([vit.cls_token.expand(t.shape[0], -1, -1), t], 1)
        t = vit.norm_pre(vit.pos_drop(t + pos))
        return vit.norm(vit.blocks(t)), grid

    def forward(self, x: torch.Tensor, modality: str = "vision") -> torch.Tensor:
        """(M, 3, H, W) frames of ``modality`` -> (M, proj_dim) projections for NT-Xent."""
        projector = self.touch_projector if modality == "touch" and self.touch_projector else None
        return (projector or self.projector)(self.forward_tokens(x, modality).mean(1))


def tower_kwargs(towers: str) -> dict[str, str]:
    """``{"towers": "separate"}`` for a two-tower E^c, else nothing: a shared E^c is built (and
    recorded) as it always was."""
    return {"towers": towers} if towers != "shared" else {}


def _projector(width: int, hidden: int, out: int) -> nn.Module:
    """SimCLR's projection head: Linear-BN-ReLU-Linear."""
    return nn.Sequential(
        nn.Linear(width, hidden),
        nn.BatchNorm1d(hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out),
    )


def _create_backbone(timm_name: str, weights: str | None, kwargs: dict[str, Any]) -> nn.Module:
    """A randomly initialised backbone of timm's layout ``timm_name`` (a ViT without timm), then
    the local file loaded strictly, if given."""
    if timm_name.startswith("vit_"):
        from convitac.models.vit import create_vit

        model = create_vit(timm_name, **kwargs)
    else:
        import timm

        model = timm.create_model(timm_name, pretrained=False, **kwargs)
    if weights is not None:
        from convitac.models.weights import load_backbone_weights

        model.weights_report = load_backbone_weights(model, weights)  # type: ignore[assignment]
    return model


def _encoder(arch: str, timm_name: str, **defaults: Any):  # type: ignore[no-untyped-def]
    def factory(**kwargs: Any) -> ContrastiveEncoder:
        return ContrastiveEncoder(arch, timm_name, **dict(defaults, **kwargs))

    return factory


# The paper's encoder: the ViT-S/16 layout DINO released (load DINO weights with weights=PATH).
ENCODERS.register("dino_vit_s16")(_encoder("dino_vit", "vit_small_patch16_224"))
ENCODERS.register("vit_tiny")(_encoder("vit", "vit_tiny_patch16_224"))
ENCODERS.register("vit_small")(_encoder("vit", "vit_small_patch16_224"))
ENCODERS.register("resnet18")(_encoder("resnet", "resnet18"))
ENCODERS.register("resnet50")(_encoder("resnet", "resnet50"))
# Small layouts for CPUs: the demo's encoder and the test variants.
ENCODERS.register("vit_micro")(
    _encoder("vit", "vit_tiny_patch16_224", embed_dim=96, depth=4, num_heads=3)
)
ENCODERS.register("dino_vit_micro")(
    _encoder("dino_vit", "vit_small_patch16_224", embed_dim=96, depth=4, num_heads=3)
)
ENCODERS.register("resnet_micro")(
    _encoder("resnet", "resnet18", layers=(1, 1, 1, 1), channels=(16, 32, 64, 96), stem_width=16)
)
ENCODERS.register("test_vit")(
    _encoder(
        "vit", "vit_tiny_patch16_224", patch_size=8, embed_dim=32, depth=1, num_heads=2, proj_dim=16
    )
)
ENCODERS.register("test_dino_vit")(
    _encoder(
        "dino_vit",
        "vit_small_patch16_224",
        patch_size=8,
        embed_dim=32,
        depth=1,
        num_heads=2,
        proj_dim=16,
    )
)
ENCODERS.register("test_resnet")(
    _encoder(
        "resnet",
        "resnet18",
        layers=(1, 1, 1, 1),
        channels=(8, 16, 32, 32),
        stem_width=8,
        proj_dim=16,
        token_grid=1,
    )
)


def create_contrastive_encoder(name: str, **kwargs: Any) -> ContrastiveEncoder:
    """Build a registered contrastive encoder, e.g. ``create_contrastive_encoder("dino_vit_s16")``."""
    return ENCODERS.create(name, **kwargs)
