"""Pretrained tactile encoders from a local file, in their published layouts, loaded strictly.

Three foundation encoders of vision-based tactile sensing are read as released (facts from their
public model code), each rebuilt as the architecture its file needs and loaded with every tensor
accounted for (missing, unexpected or mis-shaped tensors are listed; nothing is left random):

``sparsh`` (Meta; CC-BY-NC-4.0)
    A DINOv2-style ViT on two frames stacked on the channel axis (the frame at t with the frame
    at t-5: ``patch_embed.proj.weight`` of shape (D, 6, 16, 16)), layer scale in every block, no
    class token, an optional register token (``register_tokens``, in DINO/DINOv2 files), and a
    fixed sinusoidal position table computed from a buffer stored in the file
    (``pos_embed.frequency_bands``, (2, D/4)). Input: background-subtracted frames
    (``(frame - background) / 255 + 0.5``, in [0, 1]); output: the normalised patch tokens.
    ``.ckpt`` training files are read too (``teacher_encoder.backbone.``, ``target_encoder.`` or
    ``encoder.`` prefixes inside ``ckpt["model"]``).
``t3`` (MIT)
    A timm ViT whose head and final norm were deleted (``cls_token``, ``pos_embed`` of 197 rows,
    ``patch_embed``, ``blocks``, nothing else); output: all 197 tokens, not normalised.
``tvl`` (Apache-2.0)
    The tactile encoder inside a training checkpoint (``{"model", "optimizer", "epoch", "scaler",
    "args"}``, ``model`` holding ``tactile_encoder.*`` and ``logit_scale``): a timm ViT with average
    pooling (``fc_norm``, no ``norm``) and a head to the CLIP width; output: the pooled, projected
    features. ``args`` is an ``argparse.Namespace``, so the file is read with ``weights_only=True``
    and exactly that class allowed.
``timm``
    A plain timm ViT state dict (``cls_token``/``pos_embed``/``norm``; classifier dropped), the
    layout :mod:`convitac.models.weights` already reads.

:func:`load_touch_encoder` returns a :class:`TactileEncoder` whose ``forward`` takes the layout's
own input and returns its own output, so it can be checked against the original;
:class:`FoundationFrameEncoder` wraps one as ConViTac's touch encoder (per-frame patch tokens,
pooled to the model's token grid, projected to its width).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from convitac.errors import UserError
from convitac.models.encoders import pool_tokens

LAYOUTS = ("auto", "sparsh", "t3", "tvl", "timm")
SPARSH_PREFIXES = ("teacher_encoder.backbone.", "target_encoder.", "encoder.", "module.")


def read_layout_file(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a tactile encoder file (safetensors, a state dict, or a training checkpoint
    whose only non-tensor object is an ``argparse.Namespace``), unwrapped from ``model``."""
    from convitac.models.weights import read_weights_file

    path = Path(path)
    obj: Any = read_weights_file(path, "touch encoder weights", allow=[argparse.Namespace])
    if path.suffix == ".safetensors":
        return dict(obj)
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    elif isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise UserError(f"touch encoder weights {path}: expected a dict of tensors")
    return {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def detect_layout(state: dict[str, torch.Tensor]) -> str:
    """The layout a state dict is in, from its keys (an error listing them when none fits)."""
    keys = set(state)
    if any(k.startswith("tactile_encoder.") for k in keys):
        return "tvl"
    if any(k.endswith("pos_embed.frequency_bands") for k in keys):
        return "sparsh"
    if (
        "cls_token" in keys
        and "pos_embed" in keys
        and not any(k.startswith(("norm.", "fc_norm.", "head.")) for k in keys)
    ):
        return "t3"
    if "pos_embed" in keys and any(k.startswith("blocks.") for k in keys):
        return "timm"
    raise UserError(
        "cannot tell the touch encoder's layout from its keys (expected Sparsh's "
        "pos_embed.frequency_bands, TVL's tactile_encoder.*, T3's cls_token/pos_embed without a "
        f"norm, or a timm ViT); keys: {sorted(keys)[:12]}"
    )


def _strip(state: dict[str, torch.Tensor], prefixes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in state.items():
        for p in prefixes:
            if k.startswith(p):
                k = k[len(p) :]
                break
        out[k] = v
    return out


def _vit_shape(state: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Width, depth, heads, patch size and input channels of a ViT state dict."""
    w = state["patch_embed.proj.weight"]  # (D, C, p, p)
    dim, chans, patch = int(w.shape[0]), int(w.shape[1]), int(w.shape[-1])
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    hidden = int(state["blocks.0.mlp.fc1.weight"].shape[0])
    return {
        "embed_dim": dim,
        "depth": depth,
        "num_heads": max(1, dim // 64),
        "patch_size": patch,
        "in_chans": chans,
        "mlp_ratio": hidden / dim,
        "qkv_bias": "blocks.0.attn.qkv.bias" in state,
    }


def sinusoidal_table(bands: torch.Tensor, rows: int, cols: int, dim: int) -> torch.Tensor:
    """Sparsh's fixed position table, (rows*cols, dim): for the patch at integer coordinates
    (y, x), row-major, the sines then cosines of y times each band, then the same for x,
    truncated to ``dim``."""
    ys, xs = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    grid = torch.stack([ys, xs], -1).reshape(-1, 2).to(bands.dtype)  # (P, 2)
    feats = grid[:, :, None] * bands[None]  # (P, 2, nb)
    table = torch.cat([feats.sin(), feats.cos()], -1).flatten(1)  # (P, 2 * 2nb)
    return table[:, :dim]


def layout_state(layout: str, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The encoder's own tensors of a file in ``layout`` (prefixes stripped, TVL's others left)."""
    if layout == "tvl":
        return {k[len("tactile_encoder.") :]: v for k, v in state.items()
                if k.startswith("tactile_encoder.")}  # fmt: skip
    if layout == "sparsh":
        return _strip(state, SPARSH_PREFIXES)
    return dict(state)


def describe(layout: str, state: dict[str, torch.Tensor], img_size: int = 224) -> dict[str, Any]:
    """What rebuilds the architecture of a file in ``layout`` without the file (plain values,
    recorded in a model's export)."""
    state = layout_state(layout, state)
    if "patch_embed.proj.weight" not in state:
        raise UserError(
            f"the {layout} layout needs patch_embed.proj.weight; keys: {sorted(state)[:12]}"
        )
    shape = _vit_shape(state)
    if "pos_embed" in state and state["pos_embed"].ndim == 3:  # a learned table fixes the size
        rows = int(state["pos_embed"].shape[1]) - (1 if "cls_token" in state else 0)
        side = math.isqrt(rows)
        if side * side == rows:
            img_size = side * shape["patch_size"]
    return {
        "layout": layout,
        **shape,
        "img_size": img_size,
        "registers": int(state["register_tokens"].shape[1]) if "register_tokens" in state else 0,
        "layer_scale": "blocks.0.ls1.gamma" in state,
        "class_token": "cls_token" in state,
        "bands": int(state["pos_embed.frequency_bands"].shape[1])
        if "pos_embed.frequency_bands" in state
        else 0,
        "out_dim": int(state["head.weight"].shape[0]) if layout == "tvl" else 0,
    }


class TactileEncoder(nn.Module):
    """A tactile foundation encoder in one of the layouts (see the module docstring), built from
    :func:`describe`'s description (random weights; :func:`load_touch_encoder` loads a file).

    ``forward`` is the layout's own (input and output); :meth:`patch_tokens` gives every layout's
    per-patch tokens ``(M, g*g, D)`` for a frame batch.
    """

    def __init__(self, desc: dict[str, Any]) -> None:
        super().__init__()
        layout = desc["layout"]
        if layout not in LAYOUTS[1:]:
            raise UserError(f"touch encoder layout must be one of {LAYOUTS[1:]}, got {layout!r}")
        self.layout, self.desc = layout, dict(desc)
        self.in_chans, self.patch = desc["in_chans"], desc["patch_size"]
        self.embed_dim = desc["embed_dim"]
        self.registers = desc["registers"] if layout == "sparsh" else 0
        common = dict(
            img_size=desc["img_size"],
            patch_size=desc["patch_size"],
            in_chans=desc["in_chans"],
            embed_dim=desc["embed_dim"],
            depth=desc["depth"],
            num_heads=desc["num_heads"],
            mlp_ratio=desc["mlp_ratio"],
            qkv_bias=desc["qkv_bias"],
            init_values=1e-5 if desc["layer_scale"] else None,
            dynamic_img_size=True,
        )
        if layout == "sparsh":
            self.vit = VisionTransformer(
                **common, num_classes=0, global_pool="", class_token=False,
                reg_tokens=self.registers, no_embed_class=True, pos_embed="none",
            )  # fmt: skip
            self.register_buffer("frequency_bands", torch.zeros(2, desc["bands"]))
            self.trained_grid = desc["img_size"] // self.patch
        elif layout == "t3":
            self.vit = VisionTransformer(
                **common, num_classes=0, global_pool="", class_token=True, final_norm=False
            )
        elif layout == "tvl":
            self.vit = VisionTransformer(
                **common, num_classes=desc["out_dim"], global_pool="avg",
                class_token=desc["class_token"],
            )  # fmt: skip
        else:
            self.vit = VisionTransformer(
                **common, num_classes=0, global_pool="", class_token=desc["class_token"]
            )

    def load_layout(self, state: dict[str, torch.Tensor]) -> None:
        """Load a file's tensors strictly: every tensor of the architecture, nothing else."""
        state = layout_state(self.layout, state)
        if self.layout == "sparsh":
            self.get_buffer("frequency_bands").copy_(state.pop("pos_embed.frequency_bands"))
            state = {("reg_token" if k == "register_tokens" else k): v for k, v in state.items()}
        elif self.layout == "timm":  # a classifier is not part of the encoder
            state = {k: v for k, v in state.items() if not k.startswith(("head.", "fc_norm."))}
        own = self.vit.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        shapes = sorted(
            f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
            for k in set(own) & set(state)
            if state[k].shape != own[k].shape
        )
        if missing or unexpected or shapes:
            parts = []
            if missing:
                parts.append(f"missing {missing[:8]}")
            if unexpected:
                parts.append(f"unexpected {unexpected[:8]}")
            if shapes:
                parts.append(f"other shapes {shapes[:4]}")
            raise UserError(
                f"the {self.layout} layout does not fit this file: "
                + "; ".join(parts)
                + " (a wrong --model.touch_format?)"
            )
        self.vit.load_state_dict(state, strict=True)

    # ---- the layout's own forward --------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The layout's own output: Sparsh (B, 6, H, W) -> normalised patch tokens (B, P, D);
        T3 (B, 3, H, W) -> all tokens (B, 1 + P, D); TVL -> pooled features (B, D_out);
        timm -> normalised patch tokens."""
        if self.layout == "sparsh":
            return self._sparsh_tokens(x)
        if self.layout == "t3":
            vit = self.vit
            t = vit.patch_embed(x)
            t = vit._pos_embed(t)
            t = vit.norm_pre(t)
            return vit.blocks(t)  # (B, 1 + P, D), final norm deleted in the release
        if self.layout == "tvl":
            return self.vit(x)  # avg-pooled patch tokens, fc_norm, head: (B, D_out)
        tokens = self.vit.forward_features(x)
        return tokens[:, self.vit.num_prefix_tokens :]

    def _sparsh_tokens(self, x: torch.Tensor) -> torch.Tensor:
        vit = self.vit
        rows, cols = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        t = vit.patch_embed(x)  # (B, rows, cols, D) with dynamic sizes, else (B, P, D)
        t = t.reshape(t.shape[0], -1, t.shape[-1])
        g = self.trained_grid
        table = sinusoidal_table(self.get_buffer("frequency_bands"), g, g, self.embed_dim)
        if (rows, cols) != (g, g):  # as the release: the trained table, resampled bicubically
            table = rearrange(table, "(h w) d -> 1 d h w", h=g)
            table = F.interpolate(table, size=(rows, cols), mode="bicubic", align_corners=False)
            table = rearrange(table, "1 d h w -> (h w) d")
        t = t + table.to(t.dtype)
        if self.registers:
            reg: Any = vit.reg_token
            t = torch.cat([reg.expand(t.shape[0], -1, -1), t], 1)
        t = vit.blocks(vit.norm_pre(t))
        return vit.norm(t)[:, self.registers :]

    def patch_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(M, C, H, W) -> (M, g*g, D) per-patch tokens of every layout (what ConViTac pools)."""
        if self.layout == "sparsh":
            return self._sparsh_tokens(x)
        vit = self.vit
        t = vit.patch_embed(x)
        t = vit._pos_embed(t)
        t = vit.blocks(vit.norm_pre(t))
        t = vit.norm(t) if self.layout != "tvl" else vit.fc_norm(t)
        return t[:, vit.num_prefix_tokens :]


def load_touch_encoder(
    path: str | os.PathLike[str], format: str = "auto", img_size: int = 224
) -> TactileEncoder:
    """A tactile encoder from a local file in a published layout (``format``: auto, sparsh, t3,
    tvl, timm), loaded strictly; ``.weights_report`` names the file and its SHA-256."""
    from convitac.models.weights import file_sha256

    if format not in LAYOUTS:
        raise UserError(f"--model.touch_format must be one of {LAYOUTS}, got {format!r}")
    path = Path(path)
    state = read_layout_file(path)
    layout = detect_layout(state) if format == "auto" else format
    enc = TactileEncoder(describe(layout, state, img_size))
    enc.load_layout(state)
    enc.weights_report = {  # type: ignore[assignment]
        "file": str(Path(path).resolve()),
        "sha256": file_sha256(path),
        "layout": layout,
        "tensors": len(enc.vit.state_dict()),
    }
    return enc


class FoundationFrameEncoder(nn.Module):
    """A :class:`TactileEncoder` as ConViTac's per-frame touch encoder.

    ``forward((B, N, 3, H, W) normalised frames) -> (B, N, P, D)``: each frame goes through the
    encoder in its layout's input form (Sparsh: back to [0, 1] and stacked with the frame
    ``sparsh_offset`` earlier in the window, the window's first frame at the start), its patch
    tokens are pooled to ``token_grid`` and projected to ``embed_dim`` (a trainable linear map:
    the foundation encoder's width is its own). ``freeze``: the encoder is frozen and kept in
    eval mode (the frozen-encoder protocols those works report); the projection still trains.
    """

    def __init__(
        self,
        encoder: TactileEncoder,
        token_grid: int,
        embed_dim: int,
        freeze: bool = False,
        sparsh_offset: int = 5,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.token_grid = token_grid
        self.embed_dim = embed_dim
        self.freeze = freeze
        self.sparsh_offset = sparsh_offset
        self.proj = nn.Linear(encoder.embed_dim, embed_dim)
        if freeze:
            self.encoder.requires_grad_(False)
        self.weights_report = getattr(encoder, "weights_report", {"init": "random"})

    @property
    def num_tokens(self) -> int:
        return self.token_grid**2

    @property
    def vit(self) -> VisionTransformer:
        """The foundation encoder's ViT (Grad-CAM's target layers live in its blocks)."""
        return self.encoder.vit

    def train(self, mode: bool = True) -> FoundationFrameEncoder:
        super().train(mode)
        if self.freeze:
            self.encoder.eval()  # frozen: its dropout and normalisation statistics never train
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) -> (B, N, P, D)."""
        from convitac.data.transforms import MEAN, STD

        b, n = x.shape[:2]
        if self.encoder.layout == "sparsh":
            mean = torch.tensor(MEAN, device=x.device, dtype=x.dtype).view(1, 1, 3, 1, 1)
            std = torch.tensor(STD, device=x.device, dtype=x.dtype).view(1, 1, 3, 1, 1)
            unit = x * std + mean  # the [0, 1] frames Sparsh reads (background-subtracted data)
            earlier = [max(i - self.sparsh_offset, 0) for i in range(n)]
            x = torch.cat([unit, unit[:, earlier]], dim=2)  # (B, N, 6, H, W): t with t - offset
        frames = rearrange(x, "b n c h w -> (b n) c h w")
        tokens = self.encoder.patch_tokens(frames)  # ((B N), g*g, D_enc)
        grid = int(math.isqrt(tokens.shape[1]))
        tokens = pool_tokens(tokens, grid, self.token_grid)
        return rearrange(self.proj(tokens), "(b n) p d -> b n p d", b=b)
