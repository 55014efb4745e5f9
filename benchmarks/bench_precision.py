"""Stage-2 training step time of ConViTac presets in fp32 and under bf16 autocast on the CPU.

    python benchmarks/bench_precision.py

For each preset: one forward+backward+AdamW step at batch 32 on 64 px frames (3+3), both
precisions in this process; ratio = fp32 time / bf16 time (> 1: bf16 faster).
"""

from __future__ import annotations

import time

import torch

from convitac.models import create_model


def step_time(name: str, dtype: torch.dtype | None, reps: int = 8) -> float:
    torch.manual_seed(0)
    model = create_model(name, num_classes=8, conditioning="both")
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], fused=True)
    v, t = torch.randn(32, 3, 3, 64, 64), torch.randn(32, 3, 3, 64, 64)
    y = torch.randint(8, (32,))

    def step() -> None:
        with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
            loss = torch.nn.functional.cross_entropy(model(v, t).float(), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(reps):
        step()
    return (time.perf_counter() - t0) / reps


def main() -> None:
    print("| model | fp32 ms/step | bf16 ms/step | fp32/bf16 |")
    print("|---|---|---|---|")
    for name in ("convitac_micro", "convitac_tiny"):
        a, b = step_time(name, None), step_time(name, torch.bfloat16)
        print(f"| {name} | {a * 1e3:.0f} | {b * 1e3:.0f} | {a / b:.2f} |")


if __name__ == "__main__":
    main()
