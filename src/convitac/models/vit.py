"""The plain ViT that ConViTac's encoders and the contrastive encoder ``E^c`` are built from.

It is timm's ``VisionTransformer`` in the configurations this project builds (learned absolute
position embedding, optional class token, pre-norm blocks of multi-head attention and a GELU MLP,
a final LayerNorm on every token, no classifier head), written out so that building or running
one imports torch alone: importing timm loads torchvision and, through it, ``torch._dynamo``,
about three seconds of every ``convitac predict`` under torch on 2 CPU cores
(``benchmarks/bench_startup.py``). timm stays the home of the CNN trunks, the foundation
tactile encoders and any other timm architecture.

Module names, state-dict keys and shapes are timm's, so a timm or DINO ViT file loads as before
and a model trained with timm's class loads here; the construction draws the random generator
in timm's order and initialises as timm does (``init_weights_vit_timm``), so a seed gives the
same weights; ``forward_features`` computes timm's operations in timm's order, drop path
included. ``tests/models/test_vit.py`` holds all of it equal to timm bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# timm's registered ViT layouts that ContrastiveEncoder names (``timm_name``).
LAYOUTS: dict[str, dict[str, Any]] = {
    "vit_tiny_patch16_224": dict(patch_size=16, embed_dim=192, depth=12, num_heads=3),
    "vit_small_patch16_224": dict(patch_size=16, embed_dim=384, depth=12, num_heads=6),
}
# The keyword arguments this class takes, the ones a timm name may be given here.
ARGUMENTS = frozenset(
    {
        "img_size",
        "patch_size",
        "num_classes",
        "global_pool",
        "fc_norm",
        "class_token",
        "embed_dim",
        "depth",
        "num_heads",
        "mlp_ratio",
        "drop_rate",
        "drop_path_rate",
    }
)


def trunc_normal_(tensor: torch.Tensor, std: float, a: float = -2.0, b: float = 2.0) -> None:
    """timm's (and PyTorch's) truncated normal of mean 0 on ``[a, b]``, drawn the same way."""

    def cdf(x: float) -> float:
        return (1.0 + math.erf(x / math.sqrt(2.0))) / 2.0

    with torch.no_grad():
        lo, hi = cdf(a / std), cdf(b / std)
        tensor.uniform_(2 * lo - 1, 2 * hi - 1)
        tensor.erfinv_()
        tensor.mul_(std * math.sqrt(2.0))
        tensor.add_(0.0)
        tensor.clamp_(min=a, max=b)


def resample_pos_embed(posemb: torch.Tensor, grid: int, prefix: int) -> torch.Tensor:
    """A ``(1, prefix + g*g, D)`` position table resampled to ``grid x grid`` patches: bicubic with
    antialiasing, in float32, prefix rows kept (timm's ``resample_abs_pos_embed``)."""
    old = int(math.sqrt(posemb.shape[1] - prefix))
    head, table = posemb[:, :prefix], posemb[:, prefix:]
    dim, dtype = table.shape[-1], table.dtype
    x = table.float().reshape(1, old, old, -1).permute(0, 3, 1, 2)
    x = F.interpolate(x, size=(grid, grid), mode="bicubic", antialias=True)
    x = x.permute(0, 2, 3, 1).reshape(1, -1, dim).to(dtype)
    return torch.cat([head, x], dim=1) if prefix else x


class PatchEmbed(nn.Module):
    """Square patches, one convolution whose stride is its kernel, flattened to tokens."""

    def __init__(self, img_size: int, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = (patch_size, patch_size)
        self.img_size = (img_size, img_size)
        self.grid_size = (img_size // patch_size, img_size // patch_size)
        self.num_patches = self.grid_size[0] * self.grid_size[1]
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.norm = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        if (h, w) != self.img_size:
            raise ValueError(f"input of {h}x{w} px, the ViT takes {self.img_size[0]} px")
        return self.norm(self.proj(x).flatten(2).transpose(1, 2))


class Attention(nn.Module):
    """Multi-head self-attention; ``fused_attn`` picks SDPA or the explicit softmax form."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed_dim {dim} is not a multiple of num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.attn_dim = dim
        self.scale = self.head_dim**-0.5
        self.fused_attn = True
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.Identity()
        self.k_norm = nn.Identity()
        self.attn_drop = nn.Dropout(0.0)
        self.norm = nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.fused_attn:
            x = F.scaled_dot_product_attention(
                q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0
            )
        else:
            attn = (q * self.scale) @ k.transpose(-2, -1)
            x = self.attn_drop(attn.softmax(dim=-1)) @ v
        x = self.norm(x.transpose(1, 2).reshape(b, n, self.attn_dim))
        return self.proj_drop(self.proj(x))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.drop1 = nn.Dropout(0.0)
        self.norm = nn.Identity()
        self.fc2 = nn.Linear(hidden, dim)
        self.drop2 = nn.Dropout(0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.norm(self.drop1(self.act(self.fc1(x))))))


class DropPath(nn.Module):
    """Stochastic depth: each sample's residual branch dropped with probability ``drop_prob``
    in training, the kept ones scaled by ``1 / (1 - drop_prob)``."""

    def __init__(self, drop_prob: float) -> None:
        super().__init__()
        self.drop_prob = drop_prob

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1 - self.drop_prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        if keep > 0.0:
            mask.div_(keep)
        return x * mask


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm1(x))``, then ``x + mlp(norm2(x))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = nn.Identity()
        self.drop_path1: nn.Module = DropPath(drop_path) if drop_path > 0.0 else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = nn.Identity()
        self.drop_path2: nn.Module = DropPath(drop_path) if drop_path > 0.0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path1(self.ls1(self.attn(self.norm1(x))))
        return x + self.drop_path2(self.ls2(self.mlp(self.norm2(x))))


class VisionTransformer(nn.Module):
    """timm's ``VisionTransformer`` as this project configures it (module docstring).

    ``num_classes`` must be 0 and ``fc_norm`` False (the encoders read ``forward_features``:
    every token after the final norm); ``global_pool`` is kept for timm's signature only.
    """

    def __init__(
        self,
        img_size: int = 224,
        patch_size: int = 16,
        num_classes: int = 0,
        global_pool: str = "avg",
        fc_norm: bool = False,
        class_token: bool = True,
        embed_dim: int = 768,
        depth: int = 12,
        num_heads: int = 12,
        mlp_ratio: float = 4.0,
        drop_rate: float = 0.0,
        drop_path_rate: float = 0.0,
    ) -> None:
        super().__init__()
        if num_classes or fc_norm:
            raise ValueError("this ViT has no classifier head and no fc_norm (num_classes=0)")
        self.global_pool = global_pool
        self.num_features = self.embed_dim = embed_dim
        self.num_prefix_tokens = 1 if class_token else 0
        self.has_class_token = class_token
        self.patch_embed = PatchEmbed(img_size, patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim)) if class_token else None
        length = self.patch_embed.num_patches + self.num_prefix_tokens
        self.pos_embed = nn.Parameter(torch.empty(1, length, embed_dim))
        self.pos_drop = nn.Dropout(0.0)
        self.patch_drop = nn.Identity()
        self.norm_pre = nn.Identity()
        rates = [x.item() for x in torch.linspace(0, drop_path_rate, depth)]
        self.blocks = nn.Sequential(
            *[Block(embed_dim, num_heads, mlp_ratio, rates[i]) for i in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.fc_norm = nn.Identity()
        self.head_drop = nn.Dropout(drop_rate)
        self.head = nn.Identity()
        # timm's init: the position table and class token, then every Linear (in module order)
        trunc_normal_(self.pos_embed, std=0.02)
        if self.cls_token is not None:
            nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """(M, 3, H, W) -> (M, prefix + g*g, D): every token after the final LayerNorm."""
        x = self.patch_embed(x)
        if self.cls_token is not None:
            x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = self.norm_pre(self.patch_drop(self.pos_drop(x + self.pos_embed)))
        return self.norm(self.blocks(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pooled features (no head): the mean of the patch tokens, or the class token."""
        x = self.forward_features(x)
        x = x[:, self.num_prefix_tokens :].mean(1) if self.global_pool == "avg" else x[:, 0]
        return self.head(self.head_drop(self.fc_norm(x)))


def create_vit(timm_name: str, **kwargs: Any) -> nn.Module:
    """A ViT of timm's registered layout ``timm_name`` with ``kwargs`` on top: this module's class
    where it covers the layout and the arguments, else timm's own model."""
    if timm_name in LAYOUTS and set(kwargs) <= ARGUMENTS:
        return VisionTransformer(**{**LAYOUTS[timm_name], **kwargs})
    import timm

    return timm.create_model(timm_name, pretrained=False, **kwargs)
