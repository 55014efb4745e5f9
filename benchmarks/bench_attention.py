"""CEC attention kernels: ``scaled_dot_product_attention`` against the explicit softmax form.

    python benchmarks/bench_attention.py

Forward + backward of :class:`convitac.models.cec.CrossModalAttention` at CEC-like lengths, in
fp32 and under bf16 autocast, on this machine's CPU. The ratio is math time / SDPA time (> 1:
SDPA faster). ``attn_impl="auto"`` picks the explicit form on CPU from this measurement.
"""

from __future__ import annotations

import time

import torch

from convitac.models.cec import CrossModalAttention


def timed(
    attn: CrossModalAttention,
    q: torch.Tensor,
    kv: torch.Tensor,
    dtype: torch.dtype | None,
    reps: int = 20,
) -> float:
    def step() -> None:
        with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
            out = attn(q, kv)
        out.float().sum().backward()

    for _ in range(3):
        step()
    t0 = time.perf_counter()
    for _ in range(reps):
        step()
    return (time.perf_counter() - t0) / reps


def main() -> None:
    torch.manual_seed(0)
    print("| dtype | B | Lq | Lk | D | SDPA ms | math ms | math/SDPA |")
    print("|---|---|---|---|---|---|---|---|")
    for dtype in (None, torch.bfloat16):
        for lq, lk in ((32, 16), (96, 32), (192, 196)):
            b, d = 64, 192
            attn = CrossModalAttention(d, 8)
            q = torch.randn(b, lq, d, requires_grad=True)
            kv = torch.randn(b, lk, d, requires_grad=True)
            attn.attn_impl = "sdpa"
            t_sdpa = timed(attn, q, kv, dtype)
            attn.attn_impl = "math"
            t_math = timed(attn, q, kv, dtype)
            name = "bf16" if dtype else "fp32"
            print(
                f"| {name} | {b} | {lq} | {lk} | {d} | {t_sdpa * 1e3:.1f} | {t_math * 1e3:.1f} | {t_math / t_sdpa:.2f} |"
            )


if __name__ == "__main__":
    main()
