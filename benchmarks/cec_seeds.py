"""CEC against the same network without it, on the demo's material task, across world seeds.

    python benchmarks/cec_seeds.py 0 1 2

Each seed draws a new synthetic world, object split and initialisation, then runs the demo's
material comparison (Stage 1 once, Stage 2 with and without CEC). About 100 s per seed on 2 cores.
"""

from __future__ import annotations

import csv
import sys
import tempfile
from pathlib import Path

from convitac.config import build_config
from convitac.engine.demo import run_demo


def main(seeds: list[str]) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            cfg = build_config(
                "demo",
                {
                    "synthetic.seed": seed,
                    "run.seed": seed,
                    "data.split_seed": seed,
                    "run.progress": "false",
                },
            )
            out = Path(tmp) / f"seed{seed}"
            run_demo(cfg, out, tasks=("material",))
            with (out / "results.csv").open() as fh:
                rows.append((seed, next(csv.DictReader(fh))))
    print("| seed | chance | acc w/o CEC | acc CEC | CEC - w/o |")
    print("|---|---|---|---|---|")
    for seed, r in rows:
        a, b = float(r["acc_no_cec"]), float(r["acc_cec"])
        print(f"| {seed} | {float(r['chance']):.3f} | {a:.3f} | {b:.3f} | {b - a:+.3f} |")
    mean = sum(float(r["acc_cec"]) - float(r["acc_no_cec"]) for _, r in rows) / len(rows)
    print(f"mean difference over {len(rows)} seeds: {mean:+.3f}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["0", "1", "2"])
