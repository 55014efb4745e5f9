"""Did Stage 1 train? The cross-modal NT-Xent of every Stage-1 run of a study, against chance.

With ``B`` pairs per batch each of the ``2B`` embeddings has one positive among ``2B - 1``
candidates, so an encoder that has learnt no alignment scores ``ln(2B - 1)`` (5.54 at ``B`` =
128). Reads ``OUT/runs/seed<S>/s1-*/metrics.jsonl`` and ``config.yaml`` (the runs a study or a
tune writes; run directories are not committed, so the CSV is what a report commits)::

    python benchmarks/stage1_loss.py runs/modality-sim runs/modality-v3 --csv stage1_loss.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import yaml

FIELDS = [
    "out",
    "seed",
    "run",
    "batch_size",
    "steps",
    "epochs",
    "first_loss",
    "last_loss",
    "chance",
]


def stage1_runs(out: Path) -> list[dict]:
    """One row per Stage-1 run under ``out`` (a study's ``runs/`` or a tune's ``pretrain/runs/``)."""
    rows = []
    for run in sorted(out.glob("**/runs/seed*/s1-*")):
        metrics = run / "metrics.jsonl"
        if not metrics.is_file():
            continue
        epochs = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
        epochs = [r for r in epochs if r.get("stage") == "pretrain" and "train_loss" in r]
        if not epochs:
            continue
        batch = int(yaml.safe_load((run / "config.yaml").read_text())["contrastive"]["batch_size"])
        rows.append({
            "out": out.name,
            "seed": int(run.parent.name[4:]),
            "run": run.name,
            "batch_size": batch,
            "steps": int(epochs[-1]["step"]),
            "epochs": int(epochs[-1]["epochs_run"]),
            "first_loss": round(float(epochs[0]["train_loss"]), 3),
            "last_loss": round(float(epochs[-1]["train_loss"]), 3),
            "chance": round(math.log(2 * batch - 1), 3),
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("outs", nargs="+", type=Path, help="study or tune --out folders")
    ap.add_argument("--csv", type=Path, help="also write the rows here")
    args = ap.parse_args()
    rows = [r for out in args.outs for r in stage1_runs(out)]
    if not rows:
        raise SystemExit(f"no Stage-1 run with a metrics.jsonl under {[str(o) for o in args.outs]}")
    print(
        "| out | seed | batch | steps | epochs | NT-Xent, first epoch | last epoch | chance ln(2B-1) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['out']} | {r['seed']} | {r['batch_size']} | {r['steps']} | {r['epochs']} "
            f"| {r['first_loss']:.3f} | {r['last_loss']:.3f} | {r['chance']:.3f} |"
        )
    if args.csv:
        with args.csv.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
