"""How far the sim world's felt pattern stands above its sensor noise, by ``synthetic.feel_strength``.

    python benchmarks/sim_feel_signal.py --config sim --samples 24 --strengths 1 2 3 4

Each scene of chunk 0 is rendered three times at each strength, with the same scene, sensor and
noise draws: as drawn, with no micro-geometry (strength 0: the *felt pattern* is the difference),
and with its feel replaced by its block partner's (as ``render_chunk(swap="feel")``; the
difference also holds the partner's stiffness, which changes the press). Each is the RMS over
pixels and channels of the last tactile frame's difference inside the contact, on the 0-255
scale, against the per-pixel noise std the frames carry (``spec.noise`` x 255).
Prints a table and each strength's ratio to strength 1, all from this one process.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from convitac.config import build_config
from convitac.data import world_from_config
from convitac.data.worlds.sim.world import SimWorld, _scene_for, render_sample


def _rms(a: dict, b: dict) -> float | None:
    mask = a["contact_mask"] | b["contact_mask"]
    if not mask.any():
        return None
    d = a["touch"][-1].astype(np.float64) - b["touch"][-1].astype(np.float64)
    return float(np.sqrt((d[:, mask] ** 2).mean()))


def signal(world: SimWorld, samples: int, strength: float) -> tuple[float, float, float]:
    """(RMS of the felt pattern, RMS of the partner-feel difference, pixel noise std) inside the
    contact of the last tactile frame, on 0-255."""
    specs, _ = world.scene_specs(0)
    scene = _scene_for(world)
    nv, nt = world.vision_frames, world.touch_frames
    pattern, partner, noise = [], [], []
    for s in specs[:samples]:
        a = render_sample(scene, s, nv, nt, strength)
        flat = render_sample(scene, s, nv, nt, 0.0)  # the same press with no micro-geometry
        other = render_sample(scene, dataclasses.replace(s, feel=s.feel ^ 1), nv, nt, strength)
        p, q = _rms(a, flat), _rms(a, other)
        if p is None or q is None:
            continue
        pattern.append(p)
        partner.append(q)
        noise.append(s.noise * 255)
    return float(np.mean(pattern)), float(np.mean(partner)), float(np.mean(noise))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim")
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--strengths", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0])
    args = ap.parse_args()
    cfg = build_config(args.config, {"synthetic.world": "sim"})
    world = world_from_config(cfg.data, cfg.synthetic)
    print(f"sim world, {args.config} preset, {cfg.data.image_size} px, {args.samples} scenes")
    print(
        "| feel_strength | felt pattern (RMS /255) | pattern / noise | partner-feel difference "
        "(RMS /255) | difference / noise | pixel noise std (/255) | pattern vs first |"
    )
    print("|---|---|---|---|---|---|---|")
    base = None
    for k in args.strengths:
        p, d, n = signal(world, args.samples, k)
        base = base or p
        print(
            f"| {k:g} | {p:.2f} | {p / n:.2f} | {d:.2f} | {d / n:.2f} | {n:.2f} | {p / base:.2f}x |"
        )


if __name__ == "__main__":
    main()
