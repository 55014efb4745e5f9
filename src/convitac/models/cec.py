"""Contrastive Embedding Conditioning (CEC, Stage 2; Eq. 5-7).

The frozen contrastive encoder ``E^c`` turns every frame of the conditioning modalities into ``P``
tokens; their concatenation ``e^p`` (``(Nv + Nt) * P`` tokens for ``both``), projected to the fusion
width, is the query of an 8-head cross-modal attention whose keys and values are the fused tokens
``f^f``::

    Q = e^p W_q,  K = f^f W_k,  V = f^f W_v
    f^a = softmax(Q K^T / sqrt(d)) V W_0

followed by mean pooling over the query tokens. With ``cec_tokens="patch"`` the attention runs over
tokens and the query decides where to look. ``cec_tokens="pooled"`` reproduces the reference
release: one pooled query and one pooled key/value token, where the softmax is identically 1 and
the query enters only through the residual.

Controls (DESIGN section 7) swap only where the queries come from: a Stage-1 encoder (the real
thing), the same encoder architecture with random weights, frozen (``random_frozen``, built by the
caller), or ``learned`` query tokens, free parameters of the same count and no encoder at all.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from convitac.errors import UserError
from convitac.models.contrastive import ContrastiveEncoder

CONDITIONING = ("none", "vision", "touch", "both")
CONDITIONING_SOURCES = ("stage1", "random_frozen", "learned")
CEC_TOKENS = ("patch", "pooled")
ATTN_IMPLS = ("auto", "sdpa", "math")


def _cpu_bf16(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and torch.is_autocast_enabled("cpu")


class CrossModalAttention(nn.Module):
    """Multi-head attention of queries ``x`` over a ``context`` (vit-pytorch's interface).

    Args:
        dim: model width ``D`` (divisible by ``num_heads``).
        num_heads: 8 in the paper.
        attn_impl: ``sdpa`` (``scaled_dot_product_attention``), ``math`` (explicit softmax) or
            ``auto``: SDPA, except on a CPU under bf16 autocast, where the explicit form measured
            6-8x faster at CEC's lengths (benchmarks/bench_attention.py; within 10% in fp32).
    """

    def __init__(self, dim: int, num_heads: int = 8, attn_impl: str = "auto") -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        if attn_impl not in ATTN_IMPLS:
            raise ValueError(f"attn_impl must be one of {ATTN_IMPLS}, got {attn_impl!r}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.attn_impl = attn_impl
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)  # W_0

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, return_attention: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """(B, Lq, D) queries, (B, Lk, D) context -> (B, Lq, D) [, (B, heads, Lq, Lk) weights]."""
        h = self.num_heads
        q = rearrange(self.q(x), "b l (h d) -> b h l d", h=h)  # (B, h, Lq, d)
        k, v = rearrange(
            self.kv(context), "b l (two h d) -> two b h l d", two=2, h=h
        )  # (B, h, Lk, d)
        use_sdpa = self.attn_impl == "sdpa" or (self.attn_impl == "auto" and not _cpu_bf16(x))
        attn = None
        if use_sdpa and not return_attention:
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            attn = (q @ k.transpose(-2, -1) * (1.0 / math.sqrt(self.head_dim))).softmax(
                -1
            )  # (B, h, Lq, Lk)
            out = attn @ v
        out = self.proj(rearrange(out, "b h l d -> b l (h d)"))  # (B, Lq, D)
        return (out, attn) if return_attention else out  # type: ignore[return-value]


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """(M, 3, H, W) frames at ``size`` x ``size`` (bilinear, antialiased), as CEC's frozen E^c
    reads them with ``model.cec_image_size``; unchanged when already that size."""
    if frames.shape[-1] == size:
        return frames
    return F.interpolate(frames, size=size, mode="bilinear", antialias=True, align_corners=False)


class ContrastiveEmbeddingConditioning(nn.Module):
    """Frozen ``E^c`` tokens attend over the fused features; returns pooled ``(B, D)`` features.

    Args:
        encoder: the contrastive encoder; frozen here (no gradient, kept in ``eval()``). ``None``
            with ``learned_tokens`` gives the ``learned`` control: the queries are parameters.
        dim: fusion width ``D``.
        num_heads: attention heads (8 in the paper).
        conditioning: which modalities' embeddings form the query: ``vision``, ``touch``, ``both``.
        cec_tokens: ``patch`` (attention over tokens) or ``pooled`` (the reference's length one).
        residual: add the projected query to the attention output, as the reference release does.
            Off by default, as in Eq. 7: measured on the synthetic world, the residual let the
            frozen embeddings crowd out the fused path (README, "Notes on choices").
        attn_impl: see :class:`CrossModalAttention`.
        learned_tokens: ``(vision, touch)`` query token counts of the ``learned`` control (the
            counts the encoder would give: frames x P of each conditioning modality).
        shared_proj: one query projection for both modalities (Eq. 5's single projection of
            ``e^p``; chosen on val over 5 seeds, README "Notes on choices"), or one per modality.
        frames: condition on the last ``frames`` frames of each modality only (``None``: all),
            which divides ``E^c``'s cost by the frame count over ``frames``.
        image_size: run ``E^c`` on frames resized to this side (``None``: as given); its tokens are
            pooled to the same grid (or interpolated up to it), so the attention is unchanged in
            shape and ``E^c``'s cost falls with the square of the size.
        attend: ``joint`` (Eq. 6: one softmax over every fused token) or ``per_modality``: the
            queries attend to the first half of the keys (vision, ``concat`` fusion) and to the
            second half (touch) in separate softmaxes, and the two pooled outputs are
            concatenated, ``(B, 2D)``: each modality keeps a route to the head.
    """

    def __init__(
        self,
        encoder: ContrastiveEncoder | None,
        dim: int,
        num_heads: int = 8,
        conditioning: str = "both",
        cec_tokens: str = "patch",
        residual: bool = False,
        attn_impl: str = "auto",
        learned_tokens: tuple[int, int] | None = None,
        shared_proj: bool = True,
        frames: int | None = None,
        image_size: int | None = None,
        attend: str = "joint",
    ) -> None:
        super().__init__()
        if attend not in ("joint", "per_modality"):
            raise UserError(f"cec attend must be joint or per_modality, got {attend!r}")
        self.attend = attend
        if frames is not None and frames < 1:
            raise UserError(f"--model.cec_frames must be >= 1 (or null for all), got {frames}")
        if image_size is not None and image_size < 8:
            raise UserError(f"--model.cec_image_size must be >= 8 (or null), got {image_size}")
        self.frames, self.image_size = frames, image_size
        if conditioning not in CONDITIONING[1:]:
            raise UserError(
                f"conditioning must be one of {CONDITIONING[1:]} here, got {conditioning!r}"
            )
        if cec_tokens not in CEC_TOKENS:
            raise UserError(f"cec_tokens must be one of {CEC_TOKENS}, got {cec_tokens!r}")
        if encoder is None and learned_tokens is None:
            raise ValueError("CEC needs a contrastive encoder, or learned_tokens for the control")
        patch = getattr(getattr(encoder, "backbone", None), "patch_embed", None)
        if image_size is not None and patch is not None and image_size % patch.patch_size[0]:
            raise UserError(
                f"--model.cec_image_size {image_size} is not a multiple of the contrastive "
                f"encoder's {patch.patch_size[0]} px patches"
            )
        self.encoder = encoder.requires_grad_(False).eval() if encoder is not None else None
        self.queries: nn.Parameter | None = None
        self.learned_tokens = learned_tokens
        if encoder is None:
            assert learned_tokens is not None
            counts = dict(zip(("vision", "touch"), learned_tokens, strict=True))
            n = sum(counts[m] for m in self._modalities(conditioning))
            self.queries = nn.Parameter(torch.zeros(n, dim))
            nn.init.trunc_normal_(self.queries, std=0.02)
        token_dim = encoder.embed_dim if encoder is not None else dim
        self.conditioning = conditioning
        self.cec_tokens = cec_tokens
        self.residual = residual
        self.modalities = self._modalities(conditioning)
        # One projection for both modalities, or one each (the alternative); stored once either
        # way (no shared tensors, so the model exports to safetensors).
        self.shared_proj = shared_proj
        keys = ("shared",) if shared_proj else self.modalities
        self.query_proj = nn.ModuleDict({k: nn.Linear(token_dim, dim) for k in keys})
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = CrossModalAttention(dim, num_heads, attn_impl)

    @staticmethod
    def _modalities(conditioning: str) -> tuple[str, ...]:
        return ("vision", "touch") if conditioning == "both" else (conditioning,)

    @property
    def cacheable(self) -> bool:
        """True when the queries are a frozen function of the input (so can be precomputed)."""
        return self.encoder is not None

    def train(self, mode: bool = True) -> ContrastiveEmbeddingConditioning:
        super().train(mode)
        if self.encoder is not None:
            self.encoder.eval()  # the frozen encoder never leaves eval mode (BatchNorm, dropout)
        return self

    def encode(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """The query tokens: frozen ``E^c`` embeddings ``e^p`` of the conditioning modalities.

        Args:
            vision: (B, Nv, 3, H, W); touch: (B, Nt, 3, H, W).
        Returns:
            (B, Nv*P + Nt*P, Dc) for ``patch``, (B, Nv + Nt, Dc) for ``pooled`` (fewer tokens for a
            single conditioning modality), in vision-then-touch order. For the ``learned`` control,
            the query parameters expanded to the batch (with their gradient).
        """
        if self.encoder is None:
            assert self.queries is not None
            return self.queries.unsqueeze(0).expand(vision.shape[0], -1, -1)
        seqs = {
            "vision": [("vision", vision)],
            "touch": [("touch", touch)],
            "both": [("vision", vision), ("touch", touch)],
        }[self.conditioning]
        out = []
        for modality, x in seqs:
            if self.frames is not None:
                x = x[:, -self.frames :]  # the last k frames (B, k, 3, H, W)
            frames = rearrange(x, "b n c h w -> (b n) c h w")
            tok = self.encode_frames(frames, modality)  # ((B N), p, Dc)
            out.append(rearrange(tok, "(b n) p c -> b (n p) c", b=x.shape[0]))
        return torch.cat(out, 1)

    @torch.no_grad()
    def encode_frames(self, frames: torch.Tensor, modality: str = "vision") -> torch.Tensor:
        """(M, 3, H, W) single frames of ``modality`` -> (M, p, Dc) frozen tokens (resized first
        if asked; the modality picks the tower of a two-tower E^c).

        Each frame's tokens depend on that frame only, so a stream can compute them once per
        frame and keep them (``p`` is ``P``, or 1 for ``pooled``).
        """
        assert self.encoder is not None
        if self.image_size is not None:
            frames = resize_frames(frames, self.image_size)
        tok = self.encoder.forward_tokens(frames, modality)  # (M, P, Dc)
        return tok.mean(1, keepdim=True) if self.cec_tokens == "pooled" else tok

    def num_vision_tokens(self, num_tokens: int, vision_frames: int, touch_frames: int) -> int:
        """How many of ``num_tokens`` query tokens (vision first) belong to the vision frames."""
        if self.learned_tokens is not None and self.encoder is None:
            return self.learned_tokens[0] if "vision" in self.modalities else 0
        if self.conditioning == "vision":
            return num_tokens
        if self.conditioning == "touch":
            return 0
        if self.frames is not None:
            vision_frames, touch_frames = (
                min(self.frames, vision_frames),
                min(self.frames, touch_frames),
            )
        return num_tokens * vision_frames // (vision_frames + touch_frames)

    def modality_ids(self, num_vision_tokens: int, num_touch_tokens: int) -> torch.Tensor:
        n = {
            "vision": (num_vision_tokens, 0),
            "touch": (0, num_touch_tokens),
            "both": (num_vision_tokens, num_touch_tokens),
        }
        nv, nt = n[self.conditioning]
        return torch.cat([torch.zeros(nv, dtype=torch.long), torch.ones(nt, dtype=torch.long)])

    def forward(
        self,
        fused: torch.Tensor,
        tokens: torch.Tensor,
        modality_ids: torch.Tensor | int,
        return_attention: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Condition the fused features on precomputed ``E^c`` tokens.

        Args:
            fused: (B, Lk, D) fused tokens ``f^f``.
            tokens: (B, Lq, Dc) from :meth:`encode` (possibly cached).
            modality_ids: (Lq,) 0 for vision tokens, 1 for touch tokens; or the number of vision
                tokens as an int (what the model passes: no data-dependent shape, so the graph
                exports, e.g. to ONNX).
        Returns:
            (B, D) pooled conditioned features [, (B, heads, Lq, Lk) attention weights].
        """
        tokens = tokens.to(fused.dtype)
        if isinstance(modality_ids, int):
            nv = modality_ids
        else:
            nv = int((modality_ids == 0).sum())  # tokens are in vision-then-touch order
        spans = {"vision": tokens[:, :nv], "touch": tokens[:, nv:]}
        proj = {m: self.query_proj["shared" if self.shared_proj else m] for m in self.modalities}
        q = torch.cat([proj[m](spans[m]) for m in self.modalities], 1)  # (B, Lq, D)
        if self.attend == "per_modality":  # one softmax over each modality's own keys
            half = fused.shape[1] // 2
            outs: list[torch.Tensor] = []
            ws: list[torch.Tensor] = []
            for part in (fused[:, :half], fused[:, half:]):
                kv = part.mean(1, keepdim=True) if self.cec_tokens == "pooled" else part
                res = self.attn(self.norm_q(q), self.norm_kv(kv), return_attention=return_attention)
                a, w = res if return_attention else (res, None)
                outs.append((q + a if self.residual else a).mean(1))
                if w is not None:
                    ws.append(w)
            out = torch.cat(outs, -1)  # (B, 2D)
            if not return_attention:
                return out
            return out, torch.cat(ws, -1)  # type: ignore[return-value]  # each half sums to 1
        kv = fused.mean(1, keepdim=True) if self.cec_tokens == "pooled" else fused  # (B, Lk, D)
        res = self.attn(self.norm_q(q), self.norm_kv(kv), return_attention=return_attention)
        a, w = res if return_attention else (res, None)
        out = (q + a if self.residual else a).mean(1)  # (B, D)
        return (out, w) if return_attention else out  # type: ignore[return-value]
