"""ConViTac (Wu, Zhao, Luo 2025): dual ViT encoders, fusion, Contrastive Embedding Conditioning.

Data flow for ``vision (B, Nv, 3, H, W)`` and ``touch (B, Nt, 3, H, W)``::

    f^v = L_v[C(F^v)]   (B, P, D)   per-modality ViT tokens, frames concatenated + linear (Eq. 1)
    f^t = L_t[C(F^t)]   (B, P, D)
    f^f = f^v ⊕ f^t     (B, P or 2P, D)
    e^p = E^c(V, T)     (B, (Nv+Nt)P, Dc)   frozen contrastive encoder (Stage 1)
    f^a = CEC(e^p, f^f) (B, D)      cross-modal attention, pooled (Eq. 5-7)
    y   = head(f^a)     (B, classes)

With ``conditioning="none"`` the same network pools ``f^f`` directly (the fusion's own pooling:
token mean, or per-modality means concatenated for ``concat``): the "without CEC" baseline.
``conditioning_source`` picks where CEC's queries come from: ``stage1`` (the Stage-1 encoder),
``random_frozen`` (the same architecture, random weights, frozen) or ``learned`` (query parameters).

Every part is initialised from its own seed, drawn in a fixed order from the global generator, so
the encoders, fusion and head of the variants of one run start from identical weights whether or
not CEC (or which control) is built.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from convitac.errors import UserError
from convitac.models.cec import (
    CONDITIONING,
    CONDITIONING_SOURCES,
    ContrastiveEmbeddingConditioning,
)
from convitac.models.contrastive import ContrastiveEncoder, create_contrastive_encoder
from convitac.models.encoders import FrameEncoder, SequenceEncoder
from convitac.models.fusion import Fusion, create_fusion
from convitac.models.heads import ClassifierHead
from convitac.registry import MODELS


class ConViTac(nn.Module):
    """The composed model; takes built sub-modules (see :func:`create_convitac`)."""

    def __init__(
        self,
        vision_encoder: SequenceEncoder,
        touch_encoder: SequenceEncoder,
        fusion: Fusion,
        head: ClassifierHead,
        cec: ContrastiveEmbeddingConditioning | None = None,
        pool_residual: bool = False,
        mask_tokens: nn.Parameter | None = None,
        aux_heads: nn.ModuleDict | None = None,
    ) -> None:
        super().__init__()
        self.vision_encoder = vision_encoder
        self.touch_encoder = touch_encoder
        self.fusion = fusion
        self.cec = cec
        self.head = head
        self.num_classes = head.num_classes
        # the modality-use remedies (docs/training.md): the fusion's pooled features beside CEC's,
        # the tokens that replace a dropped modality, the unimodal heads of the auxiliary loss
        self.pool_residual = pool_residual and cec is not None
        self.mask_tokens = mask_tokens  # (2, D): vision, touch; training only
        self.aux_heads = aux_heads  # {"vision", "touch"}: Linear(D, classes); training only

    def strip_training_parts(self) -> ConViTac:
        """Remove what only training uses (mask tokens, auxiliary heads): an export has neither,
        and its logits do not depend on them."""
        self.mask_tokens = None
        self.aux_heads = None
        return self

    @property
    def conditioning(self) -> str:
        return self.cec.conditioning if self.cec is not None else "none"

    def contrastive_tokens(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor | None:
        """Frozen ``E^c`` tokens for ``forward(..., tokens=)``; cacheable when inputs are fixed.

        ``None`` without CEC and for the ``learned`` control (its queries are parameters).
        """
        if self.cec is None or not self.cec.cacheable:
            return None
        return self.cec.encode(vision, touch)

    def forward_features(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        tokens: torch.Tensor | None = None,
        return_attention: bool = False,
    ) -> Any:
        """(B, Nv, 3, H, W), (B, Nt, 3, H, W) -> (B, D) [, attention (B, heads, Lq, Lk)]."""
        if self.cec is not None and tokens is None:
            tokens = self.cec.encode(vision, touch)
        for x, enc in ((vision, self.vision_encoder), (touch, self.touch_encoder)):
            if x.ndim != 5 or x.shape[1] != enc.num_frames:
                raise ValueError(f"expected (B, {enc.num_frames}, 3, H, W), got {tuple(x.shape)}")
        return self.features_from_frame_tokens(
            self.vision_encoder.frames(vision),
            self.touch_encoder.frames(touch),
            tokens,
            return_attention,
        )

    def features_from_frame_tokens(
        self,
        vision_tokens: torch.Tensor,
        touch_tokens: torch.Tensor,
        tokens: torch.Tensor | None = None,
        return_attention: bool = False,
    ) -> Any:
        """The model after its per-frame work: (B, Nv, P, D), (B, Nt, P, D) frame tokens of the two
        ViTs and the ``E^c`` query tokens -> (B, D). What a stream calls with kept tokens."""
        feats, attn, _ = self._features(vision_tokens, touch_tokens, tokens, None, return_attention)
        return (feats, attn) if return_attention else feats

    def _features(
        self,
        vision_tokens: torch.Tensor,
        touch_tokens: torch.Tensor,
        tokens: torch.Tensor | None,
        drop: torch.Tensor | None = None,
        return_attention: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, torch.Tensor]]:
        """Features, CEC's attention (or ``None``) and each modality's pooled tokens (B, D).

        ``drop`` (B,) replaces a sample's vision (1) or touch (2) tokens by the learned mask
        token before fusion (modality dropout, training only; 0 keeps both)."""
        v = self.vision_encoder.combine(vision_tokens)  # (B, P, D)
        t = self.touch_encoder.combine(touch_tokens)
        if drop is not None and self.mask_tokens is not None:
            m = self.mask_tokens.to(v.dtype)
            v = torch.where((drop == 1)[:, None, None], m[0].expand_as(v), v)
            t = torch.where((drop == 2)[:, None, None], m[1].expand_as(t), t)
        parts = {"vision": v.mean(1), "touch": t.mean(1)}
        fused = self.fusion(v, t)  # (B, L, D)
        if self.cec is None:
            return self.fusion.pool(fused), None, parts  # type: ignore[operator]
        if tokens is None:
            raise ValueError("features_from_frame_tokens needs the E^c tokens when CEC is on")
        nv = self.cec.num_vision_tokens(
            tokens.shape[1], vision_tokens.shape[1], touch_tokens.shape[1]
        )
        res = self.cec(fused, tokens, nv, return_attention=return_attention)
        feats, attn = res if return_attention else (res, None)
        if self.pool_residual:  # the fusion's own pooled path kept beside CEC's
            feats = torch.cat([feats, self.fusion.pool(fused)], -1)  # type: ignore[operator]
        return feats, attn, parts

    def forward_train(
        self,
        vision: torch.Tensor,
        touch: torch.Tensor,
        tokens: torch.Tensor | None = None,
        drop: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Logits and, with auxiliary heads, each modality's unimodal logits (``{}`` without):
        the training step's forward (``drop``: see :meth:`_features`)."""
        if self.cec is not None and tokens is None:
            tokens = self.cec.encode(vision, touch)
        feats, _, parts = self._features(
            self.vision_encoder.frames(vision), self.touch_encoder.frames(touch), tokens, drop
        )
        aux = {}
        if self.aux_heads is not None:
            aux = {m: self.aux_heads[m](parts[m]) for m in ("vision", "touch")}
        return self.forward_head(feats), aux

    def forward_head(self, x: torch.Tensor, pre_logits: bool = False) -> torch.Tensor:
        return self.head(x, pre_logits=pre_logits)

    def forward(
        self, vision: torch.Tensor, touch: torch.Tensor, tokens: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.forward_head(self.forward_features(vision, touch, tokens))

    def weights_report(self) -> dict[str, Any]:
        """Where each trainable encoder's initial weights came from (file + SHA-256, or random)."""
        return {
            "vision_encoder": self.vision_encoder.frames.weights_report,
            "touch_encoder": self.touch_encoder.frames.weights_report,
        }

    def cam_target_layers(self) -> dict[str, nn.Module]:
        """Layers whose activations Grad-CAM explains: the last block of each modality's ViT."""
        return {
            "vision": self.vision_encoder.frames.vit.blocks[-1].norm1,
            "touch": self.touch_encoder.frames.vit.blocks[-1].norm1,
        }


def create_convitac(
    num_classes: int = 8,
    img_size: int = 64,
    vision_frames: int = 3,
    touch_frames: int = 3,
    patch_size: int = 16,
    embed_dim: int = 192,
    depth: int = 12,
    num_heads: int = 3,
    token_grid: int = 4,
    fusion: str = "concat",
    conditioning: str = "both",
    conditioning_source: str = "stage1",
    cec_tokens: str = "patch",
    cec_heads: int = 8,
    cec_residual: bool = False,
    cec_shared_proj: bool = True,
    attn_impl: str = "auto",
    contrastive_encoder: ContrastiveEncoder | None = None,
    contrastive_name: str = "vit_tiny",
    drop_rate: float = 0.0,
    drop_path_rate: float = 0.0,
    vision_weights: str | None = None,
    touch_weights: str | None = None,
    cec_frames: int | None = None,
    cec_image_size: int | None = None,
    touch_layout: dict[str, Any] | None = None,
    freeze_touch: bool = False,
    touch_offset: int = 5,
    cec_pool_residual: bool = False,
    cec_attend: str = "joint",
    mask_tokens: bool = False,
    aux_heads: bool = False,
) -> ConViTac:
    """Build ConViTac from keyword hyperparameters (timm style).

    ``contrastive_encoder`` is the Stage-1 encoder to condition on; when it is ``None`` and
    conditioning is on (``stage1`` or ``random_frozen``), a randomly initialised
    ``contrastive_name`` encoder is built and frozen: the ``random_frozen`` control, and what shape
    checks use. ``learned`` builds no encoder: the queries are parameters, as many as the encoder
    would give (frames x ``token_grid**2``; one per frame for ``cec_tokens="pooled"``).
    ``vision_weights`` / ``touch_weights`` initialise each modality's ViT from a local file (see
    :func:`~convitac.models.weights.load_backbone_weights`). ``cec_frames`` and ``cec_image_size``
    make ``E^c`` cheap (the last k frames only; frames resized for it): see
    :class:`~convitac.models.cec.ContrastiveEmbeddingConditioning`. ``touch_layout`` (a
    :func:`~convitac.models.tactile.describe` dict) makes the touch encoder a tactile foundation
    encoder (Sparsh, T3, TVL) of that architecture, loaded from ``touch_weights`` when given and
    frozen with ``freeze_touch``; ``touch_offset`` is Sparsh's frame offset.

    The modality-use remedies: ``cec_pool_residual`` concatenates the fusion's own pooled
    features to CEC's output; ``cec_attend="per_modality"`` gives the vision and the touch keys a
    softmax each (``concat`` fusion only); ``mask_tokens`` adds the learned tokens that modality
    dropout puts in place of a modality, ``aux_heads`` a unimodal head per encoder (both only
    for training: :meth:`ConViTac.strip_training_parts`).
    """
    if conditioning not in CONDITIONING:
        raise UserError(f"conditioning must be one of {CONDITIONING}, got {conditioning!r}")
    if conditioning_source not in CONDITIONING_SOURCES:
        raise UserError(
            f"conditioning_source must be one of {CONDITIONING_SOURCES}, got {conditioning_source!r}"
        )
    checks = [("num_heads", num_heads)] + (
        [("cec_heads", cec_heads)] if conditioning != "none" else []
    )
    for name, n_heads in checks:
        if embed_dim % n_heads:
            raise UserError(
                f"--model.embed_dim {embed_dim} must be divisible by the attention heads "
                f"({name} {n_heads}): e.g. {n_heads * max(1, round(embed_dim / n_heads))}"
            )
    if cec_attend not in ("joint", "per_modality"):
        raise UserError(f"--model.cec_attend must be joint or per_modality, got {cec_attend!r}")
    if cec_attend == "per_modality" and fusion != "concat":
        raise UserError(
            f"--model.cec_attend per_modality needs --model.fusion concat: {fusion} fusion's "
            "tokens mix both modalities, so there are no vision keys and touch keys to split"
        )
    if (cec_pool_residual or cec_attend != "joint") and conditioning == "none":
        raise UserError(
            "--model.cec_pool_residual and --model.cec_attend per_modality change CEC; with "
            "--model.conditioning none there is no CEC"
        )
    if cec_frames is not None and cec_frames > max(vision_frames, touch_frames):
        raise UserError(
            f"--model.cec_frames {cec_frames}: the samples have {vision_frames} vision and "
            f"{touch_frames} touch frames (at most {max(vision_frames, touch_frames)}; null for all)"
        )
    # One seed per part, drawn in a fixed order: a part's initial weights do not depend on which
    # other parts exist (paired runs of the variants share encoders, fusion and head).
    seeds = torch.randint(2**62, (5,)).tolist()

    def seeded(i: int, build: Callable[[], nn.Module]) -> Any:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seeds[i])
            return build()

    def encoder(n: int, weights: str | None) -> SequenceEncoder:
        frames = FrameEncoder(
            img_size,
            patch_size,
            embed_dim,
            depth,
            num_heads,
            token_grid=token_grid,
            drop_path_rate=drop_path_rate,
            weights=weights,
        )
        return SequenceEncoder(frames, n)

    vision_encoder = seeded(0, lambda: encoder(vision_frames, vision_weights))
    if touch_layout is not None and touch_layout.get("layout") != "timm":

        def foundation() -> SequenceEncoder:
            from convitac.models.tactile import (
                FoundationFrameEncoder,
                TactileEncoder,
                load_touch_encoder,
            )

            if touch_weights is not None:
                enc = load_touch_encoder(
                    touch_weights, touch_layout["layout"], int(touch_layout["img_size"])
                )
            else:  # an export being rebuilt: its weights come with the model
                enc = TactileEncoder(touch_layout)
            frames = FoundationFrameEncoder(enc, token_grid, embed_dim, freeze_touch, touch_offset)
            return SequenceEncoder(frames, touch_frames)  # type: ignore[arg-type]

        touch_encoder = seeded(1, foundation)
    else:
        touch_encoder = seeded(1, lambda: encoder(touch_frames, touch_weights))
        if freeze_touch:
            touch_encoder.frames.requires_grad_(False)
    fuse = seeded(2, lambda: create_fusion(fusion, embed_dim))
    cec = None
    if conditioning != "none":

        def build_cec() -> ContrastiveEmbeddingConditioning:
            per_frame = 1 if cec_tokens == "pooled" else token_grid**2
            learned = conditioning_source == "learned"
            enc = None
            if not learned:
                enc = contrastive_encoder or create_contrastive_encoder(
                    contrastive_name, img_size=img_size
                )
            return ContrastiveEmbeddingConditioning(
                enc,
                embed_dim,
                cec_heads,
                conditioning,
                cec_tokens,
                cec_residual,
                attn_impl,
                learned_tokens=(
                    min(vision_frames, cec_frames or vision_frames) * per_frame,
                    min(touch_frames, cec_frames or touch_frames) * per_frame,
                )
                if learned
                else None,
                shared_proj=cec_shared_proj,
                frames=cec_frames,
                image_size=cec_image_size,
                attend=cec_attend,
            )

        cec = seeded(3, build_cec)
    head_dim = fuse.pooled_dim if cec is None else embed_dim * (2 if cec_attend != "joint" else 1)
    if cec is not None and cec_pool_residual:
        head_dim += fuse.pooled_dim
    head = seeded(4, lambda: ClassifierHead(head_dim, num_classes, drop_rate))
    # training-only parts draw their own seeds after the others, and only when asked for, so the
    # default model's initial weights and the RNG state after it are unchanged
    masks = heads = None
    if mask_tokens or aux_heads:
        more = torch.randint(2**62, (2,)).tolist()
        if mask_tokens:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(more[0])
                masks = nn.Parameter(nn.init.trunc_normal_(torch.zeros(2, embed_dim), std=0.02))
        if aux_heads:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(more[1])
                heads = nn.ModuleDict(
                    {m: nn.Linear(embed_dim, num_classes) for m in ("vision", "touch")}
                )
    return ConViTac(
        vision_encoder=vision_encoder,
        touch_encoder=touch_encoder,
        fusion=fuse,
        head=head,
        cec=cec,
        pool_residual=cec_pool_residual,
        mask_tokens=masks,
        aux_heads=heads,
    )


def _variant(**defaults: Any):  # type: ignore[no-untyped-def]
    def factory(**kwargs: Any) -> ConViTac:
        return create_convitac(**dict(defaults, **kwargs))

    factory.defaults = dict(defaults)  # type: ignore[attr-defined]  # what the size fixes
    return factory


# ViT-S/16 and ViT-Ti/16 layouts per modality; micro for CPU demos; test_* for the test suite.
MODELS.register("convitac_small")(
    _variant(embed_dim=384, depth=12, num_heads=6, contrastive_name="dino_vit_s16")
)
MODELS.register("convitac_tiny")(
    _variant(embed_dim=192, depth=12, num_heads=3, contrastive_name="vit_tiny")
)
MODELS.register("convitac_micro")(
    _variant(embed_dim=64, depth=2, num_heads=4, contrastive_name="vit_micro")
)
MODELS.register("test_convitac")(
    _variant(
        img_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2, contrastive_name="test_vit"
    )
)
