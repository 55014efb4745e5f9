"""Procedural world generation speed: samples/s by world version, thread count and frame count.

    python benchmarks/bench_synthetic.py

Prints a table and each row's ratio to the first row (world v3, the default; 1 thread, the
demo's 3+3 frames, 64 px), all measured in this one process. (The sim world prints its own rate
when it renders: ``convitac data synth --config sim``.)
"""

from __future__ import annotations

import time

import torch

from convitac.config import build_config
from convitac.data import world_from_config


def rate(version: int, threads: int, frames: int, size: int, n: int = 1024) -> float:
    torch.set_num_threads(threads)
    cfg = build_config(
        "demo",
        {
            "synthetic.version": version,
            "data.image_size": size,
            "data.vision_frames": frames,
            "data.touch_frames": frames,
        },
    )
    world = world_from_config(cfg.data, cfg.synthetic)
    world.generate(256)  # warm-up (noise banks, allocator)
    best = 0.0
    for _ in range(5):  # best of 5: the machine is shared and noisy
        t0 = time.perf_counter()
        world.generate(n)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main() -> None:
    rows = [(3, 1, 3, 64), (3, 2, 3, 64), (3, 1, 1, 64), (3, 1, 3, 32), (2, 1, 3, 64)]
    results = [(v, t, f, s, rate(v, t, f, s)) for v, t, f, s in rows]
    ref = results[0][4]
    print("| world | threads | frames per modality | px | samples/s | frames/s | ratio |")
    print("|---|---|---|---|---|---|---|")
    for v, t, f, s, r in results:
        print(f"| v{v} | {t} | {f} | {s} | {r:.0f} | {r * 2 * f:.0f} | {r / ref:.2f} |")


if __name__ == "__main__":
    main()
