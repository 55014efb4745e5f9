"""Per-modality encoders: a ViT (timm's layout, :mod:`convitac.models.vit`) on every frame, then the
paper's frame fusion (Eq. 1)."""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing is ever downloaded

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from convitac.errors import UserError
from convitac.models.vit import VisionTransformer


def pool_tokens(tokens: torch.Tensor, grid: int, token_grid: int) -> torch.Tensor:
    """Average-pool a square token map to ``token_grid x token_grid`` tokens (a smaller map, as
    from a lower-resolution input, is interpolated up to it bilinearly).

    Args:
        tokens: (M, grid*grid, D).
    Returns:
        (M, token_grid*token_grid, D).
    """
    if grid == token_grid:
        return tokens
    x = rearrange(tokens, "m (h w) d -> m d h w", h=grid)  # (M, D, g, g)
    if grid < token_grid:
        x = F.interpolate(x, size=token_grid, mode="bilinear", align_corners=False)
    else:
        x = F.adaptive_avg_pool2d(x, token_grid)  # (M, D, t, t)
    return rearrange(x, "m d h w -> m (h w) d")


class FrameEncoder(nn.Module):
    """A ViT applied to every frame of a sequence, returning ``P`` patch tokens per frame.

    Args:
        img_size: frame side in pixels.
        patch_size: ViT patch side; the native grid is ``img_size // patch_size``.
        embed_dim, depth, num_heads, mlp_ratio: the ViT layout (timm names).
        token_grid: side of the output token grid; ``P = token_grid**2`` (the paper uses P = 16).
            A larger native grid is average-pooled down to it.
        drop_rate, drop_path_rate: regularisation, as in timm.
        weights: a local ViT file (timm/ImageNet or DINO ViT layout, class token or not) loaded
            strictly, position embeddings resampled to this grid; ``weights_report`` says what
            was loaded (file, SHA-256) or ``{"init": "random"}``.
    """

    def __init__(
        self,
        img_size: int = 64,
        patch_size: int = 16,
        embed_dim: int = 192,
        depth: int = 12,
        num_heads: int = 3,
        mlp_ratio: float = 4.0,
        token_grid: int = 4,
        drop_rate: float = 0.0,
        drop_path_rate: float = 0.0,
        weights: str | None = None,
    ) -> None:
        super().__init__()
        if img_size % patch_size:
            raise UserError(f"img_size {img_size} is not a multiple of patch_size {patch_size}")
        self.grid = img_size // patch_size
        if token_grid > self.grid:
            raise UserError(
                f"--model.token_grid {token_grid} exceeds the {self.grid}x{self.grid} patch grid of "
                f"{img_size} px frames with {patch_size} px patches: use --model.token_grid "
                f"{self.grid} or less, or --data.image_size {token_grid * patch_size} or more"
            )
        self.token_grid = token_grid
        self.embed_dim = embed_dim
        self.vit: Any = VisionTransformer(
            img_size=img_size,
            patch_size=patch_size,
            num_classes=0,
            global_pool="avg",
            fc_norm=False,  # the final LayerNorm on every token (forward_features), not after pooling
            class_token=False,
            embed_dim=embed_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            drop_rate=drop_rate,
            drop_path_rate=drop_path_rate,
        )
        self.weights_report: dict[str, Any] = {"init": "random"}
        if weights is not None:
            from convitac.models.weights import load_backbone_weights

            self.weights_report = load_backbone_weights(self.vit, weights)

    @property
    def num_tokens(self) -> int:
        return self.token_grid**2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) -> (B, N, P, D)."""
        b = x.shape[0]
        frames = rearrange(x, "b n c h w -> (b n) c h w")
        tokens = self.vit.forward_features(frames)  # ((B N), g*g, D); no prefix tokens
        tokens = pool_tokens(tokens, self.grid, self.token_grid)  # ((B N), P, D)
        return rearrange(tokens, "(b n) p d -> b n p d", b=b)


class SequenceEncoder(nn.Module):
    """One modality's encoder: frame tokens, channel-concatenated over frames, then linear (Eq. 1).

    ``f = L[C(F)]``: the ``N`` frame token maps ``(P, D)`` are concatenated along the channel axis to
    ``(P, N*D)`` and a linear layer maps ``N*D -> D``.
    """

    def __init__(self, frames: FrameEncoder, num_frames: int) -> None:
        super().__init__()
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        self.frames = frames
        self.num_frames = num_frames
        self.proj = nn.Linear(num_frames * frames.embed_dim, frames.embed_dim)

    @property
    def num_tokens(self) -> int:
        return self.frames.num_tokens

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) -> (B, P, D)."""
        if x.ndim != 5 or x.shape[1] != self.num_frames:
            raise ValueError(f"expected (B, {self.num_frames}, 3, H, W), got {tuple(x.shape)}")
        return self.combine(self.frames(x))

    def combine(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, N, P, D) per-frame tokens -> (B, P, D): Eq. 1's concatenation and linear map.

        Split from :meth:`forward` so a stream can encode each frame once and keep its tokens.
        """
        if tokens.ndim != 4 or tokens.shape[1] != self.num_frames:
            raise ValueError(
                f"expected (B, {self.num_frames}, 3, H, W) frames, got {tokens.shape[1]} frames"
            )
        return self.proj(rearrange(tokens, "b n p d -> b p (n d)"))  # (B, P, D)
