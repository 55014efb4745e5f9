"""Speed options that leave the numbers alone: the attention kernel per device, dtype and phase,
the ViT patch embedding as a matmul, and ``torch.compile``. Each is tested for identical outputs
(``tests/models/test_speed.py``) and measured by ``benchmarks/bench_paper_scale.py``.
"""

from __future__ import annotations

import types

import torch
import torch.nn.functional as F
from torch import nn

from convitac.errors import UserError

ATTENTION = ("auto", "sdpa", "math")


def attention_kernel(impl: str, device_type: str, dtype: torch.dtype | None, training: bool) -> str:
    """The attention kernel to use: ``sdpa`` (``F.scaled_dot_product_attention``) or ``math``.

    ``auto`` takes the explicit form for training on a CPU under bf16, where SDPA's backward is
    slower (``benchmarks/bench_paper_scale.py --sections kernels``: a ViT-S/16 at 224 px on 16
    frames trains 1.32x faster with the explicit form, and infers 1.12x faster with SDPA), and
    SDPA everywhere else (on CUDA it dispatches to flash / memory-efficient kernels).
    """
    if impl not in ATTENTION:
        raise UserError(f"--run.attention must be one of {ATTENTION}, got {impl!r}")
    if impl != "auto":
        return impl
    return "math" if device_type == "cpu" and dtype == torch.bfloat16 and training else "sdpa"


def set_attention(model: nn.Module, kernel: str, include_cec: bool = True) -> int:
    """Point attention modules at ``kernel``: timm's ``Attention`` (its ``fused_attn`` switch)
    and, with ``include_cec``, CEC's cross-attention (``attn_impl``; left out, it keeps its own
    ``auto`` rule, measured for its short sequences: ``benchmarks/bench_attention.py``).
    Returns how many modules were set."""
    if kernel not in ("sdpa", "math"):
        raise ValueError(f"kernel must be 'sdpa' or 'math', got {kernel!r}")
    n = 0
    for m in model.modules():
        if hasattr(m, "fused_attn"):
            setattr(m, "fused_attn", kernel == "sdpa")  # noqa: B010  (typed as Module attr)
            n += 1
        elif hasattr(m, "attn_impl") and include_cec:
            setattr(m, "attn_impl", kernel)  # noqa: B010
            n += 1
    return n


def _patchify_linear(self: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """A patch-embedding convolution (kernel = stride, no padding) as one matmul on the patches.

    The same weights and the same sums as the convolution, in another order: (B, C, H, W) ->
    (B, D, H/p, W/p).
    """
    b, c, h, w = x.shape
    p, q = self.kernel_size
    gh, gw = h // p, w // q
    patches = x.reshape(b, c, gh, p, gw, q).permute(0, 2, 4, 1, 3, 5).reshape(b * gh * gw, -1)
    y = F.linear(patches, self.weight.reshape(self.out_channels, -1), self.bias)
    return y.reshape(b, gh, gw, -1).permute(0, 3, 1, 2)


def set_patch_embed(model: nn.Module, kernel: str) -> int:
    """``matmul``: every ViT patch embedding (a convolution whose stride is its kernel) runs as a
    matmul over the patches (CPU: its backward is a GEMM instead of oneDNN's strided convolution
    backward); ``conv``: the convolution. State-dict keys do not change. Returns the count."""
    if kernel not in ("conv", "matmul"):
        raise ValueError(f"kernel must be 'conv' or 'matmul', got {kernel!r}")
    n = 0
    for m in model.modules():
        conv = getattr(m, "proj", None)
        if type(m).__name__ != "PatchEmbed" or not isinstance(conv, nn.Conv2d):
            continue
        if conv.stride != conv.kernel_size or conv.padding != (0, 0) or conv.groups != 1:
            continue
        if kernel == "matmul":
            conv.forward = types.MethodType(_patchify_linear, conv)  # type: ignore[method-assign]
        elif "forward" in conv.__dict__:
            del conv.forward
        n += 1
    return n


def maybe_compile(model: nn.Module, enabled: bool) -> nn.Module:
    """``torch.compile`` the module in place (its state-dict keys stay as they are)."""
    if enabled:
        model.compile()
    return model
