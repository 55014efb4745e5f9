"""Synthetic world generation speed: samples/s by thread count and frame count.

    python benchmarks/bench_synthetic.py

Prints a table and each row's ratio to the first row (1 thread, the demo's 3+3 frames, 64 px),
all measured in this one process.
"""

from __future__ import annotations

import time

import torch

from convitac.data.worlds.procedural import SyntheticWorld


def rate(threads: int, frames: int, size: int, n: int = 1024) -> float:
    torch.set_num_threads(threads)
    world = SyntheticWorld(image_size=size, vision_frames=frames, touch_frames=frames)
    world.generate(256)  # warm-up (noise banks, allocator)
    best = 0.0
    for _ in range(5):  # best of 5: the machine is shared and noisy
        t0 = time.perf_counter()
        world.generate(n)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main() -> None:
    rows = [(1, 3, 64), (2, 3, 64), (1, 1, 64), (1, 3, 32)]
    results = [(t, f, s, rate(t, f, s)) for t, f, s in rows]
    ref = results[0][3]
    print("| threads | frames per modality | px | samples/s | frames/s | ratio |")
    print("|---|---|---|---|---|---|")
    for t, f, s, r in results:
        print(f"| {t} | {f} | {s} | {r:.0f} | {r * 2 * f:.0f} | {r / ref:.2f} |")


if __name__ == "__main__":
    main()
