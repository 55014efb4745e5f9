"""Did Stage 1 train? The cross-modal NT-Xent of every Stage-1 run of a study, against chance.

With ``B`` pairs per batch each of the ``2B`` embeddings has one positive among ``2B - 1``
candidates, so an encoder that has learnt no alignment scores ``ln(2B - 1)`` (5.54 at ``B`` =
128). Runs that log Stage 1's val score (since 2026-12-24) add the last epoch's val NT-Xent over
the ``N`` val pairs against its chance ``ln(2N - 1)``, the val retrieval top-1 and the "not
trained" mark (:func:`convitac.engine.pretrain.stage1_not_trained`, the permutation test, with
its p and, on a world, the share of the Stage-1 ceiling captured, NT-Xent and same-label top-1); older runs leave them empty, and ``--curves`` writes every epoch's val score. Reads ``metrics.jsonl`` and
``config.yaml`` of ``OUT/runs/seed<S>/s1-*`` (a study or a tune) and of ``convitac pretrain`` runs
(``OUT`` itself or the run folders in it); run directories are not committed, so the CSVs are
what a report commits::

    python benchmarks/stage1_loss.py runs/modality-sim runs/modality-v3 --csv stage1_loss.csv
    python benchmarks/stage1_loss.py runs/s1-budget --csv stage1_val.csv --curves stage1_val_curves.csv --png stage1_val.png
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import yaml

from convitac.engine.pretrain import ENCODER_FILE, stage1_not_trained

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
# the last epoch's val score (empty for a run from before Stage 1 logged one)
VAL_FIELDS = [
    "val_nt_xent",
    "val_chance",
    "val_top1",
    "val_label_top1",
    "val_label_chance",
    "val_perm_p",
    "val_captured",
    "val_label_captured",  # the same-label top-1's share of its ceiling (empty off a world)
    "not_trained",
]
FIELDS += VAL_FIELDS


def _round(x: object) -> object:
    return "" if x is None else round(float(x), 4)  # type: ignore[arg-type]


def _runs(out: Path) -> list[Path]:
    runs = sorted(out.glob("**/runs/seed*/s1-*"))  # a study's or a tune's Stage-1 jobs
    # and `convitac pretrain` runs: OUT itself or the runs directly in it, E^c's file beside them
    return runs + [r for r in (out, *sorted(out.iterdir())) if (r / ENCODER_FILE).is_file()]


def _epochs(run: Path) -> list[dict]:
    metrics = run / "metrics.jsonl"
    if not metrics.is_file():
        return []
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("stage") == "pretrain" and "train_loss" in r]


def _seed(run: Path) -> int:
    if run.parent.name.startswith("seed"):
        return int(run.parent.name[4:])
    config = yaml.safe_load((run / "config.yaml").read_text())
    return int(config.get("run", {}).get("seed", 0))


def stage1_runs(out: Path) -> list[dict]:
    """One row per Stage-1 run under ``out``: a study's ``runs/``, a tune's ``pretrain/runs/``, or
    ``convitac pretrain`` runs (``out`` itself or the run folders in it)."""
    rows = []
    for run in _runs(out):
        epochs = _epochs(run)
        if not epochs:
            continue
        config = yaml.safe_load((run / "config.yaml").read_text())
        batch = int(config["contrastive"]["batch_size"])
        last = epochs[-1]
        val = (
            {
                "val_nt_xent": round(float(last["val_nt_xent"]), 3),
                "val_chance": round(float(last["val_nt_xent_chance"]), 3),
                "val_top1": round(float(last["val_top1"]), 4),
                "val_label_top1": _round(last.get("val_label_top1")),
                "val_label_chance": _round(last.get("val_label_chance")),
                "val_perm_p": _round(last.get("val_perm_p")),
                "val_captured": _round(last.get("val_captured")),
                "val_label_captured": _round(last.get("val_label_captured")),
                # the permutation test; a run from before it logged no p: unknown, left empty
                "not_trained": stage1_not_trained(last["val_perm_p"])
                if "val_perm_p" in last
                else "",
            }
            if "val_nt_xent" in last
            else dict.fromkeys(VAL_FIELDS, "")
        )
        rows.append({
            "out": out.name,
            "seed": _seed(run),
            "run": run.name,
            "batch_size": batch,
            "steps": int(last["step"]),
            "epochs": int(last["epochs_run"]),
            "first_loss": round(float(epochs[0]["train_loss"]), 3),
            "last_loss": round(float(last["train_loss"]), 3),
            "chance": round(math.log(2 * batch - 1), 3),
            **val,
        })  # fmt: skip
    return rows


CURVE_FIELDS = [
    "out",
    "seed",
    "run",
    "epoch",
    "train_loss",
    "val_nt_xent",
    "val_nt_xent_chance",
    "val_top1",
    "val_label_top1",
    "val_perm_p",
    "val_captured",
    "val_label_captured",
]


def stage1_curves(out: Path) -> list[dict]:
    """Every epoch of every Stage-1 run under ``out`` that logs the val score (1-based epochs)."""
    rows = []
    for run in _runs(out):
        for e in _epochs(run):
            if "val_nt_xent" in e:
                rows.append({
                    "out": out.name, "seed": _seed(run), "run": run.name,
                    "epoch": int(e["epochs_run"]),
                    "train_loss": round(float(e["train_loss"]), 4),
                    "val_nt_xent": round(float(e["val_nt_xent"]), 4),
                    "val_nt_xent_chance": round(float(e["val_nt_xent_chance"]), 4),
                    "val_top1": round(float(e["val_top1"]), 4),
                    "val_label_top1": _round(e.get("val_label_top1")),
                    "val_perm_p": _round(e.get("val_perm_p")),
                    "val_captured": _round(e.get("val_captured")),
                    "val_label_captured": _round(e.get("val_label_captured")),
                })  # fmt: skip
    return rows


def plot_curves(curves: list[dict], path: Path) -> None:
    """Per run, training and val NT-Xent over epochs, each as its distance to its own chance
    (``chance - loss``: above 0 the encoder aligns, below it ranks the true pair worse than none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict[tuple, list[dict]] = {}
    for c in curves:
        runs.setdefault((c["out"], c["seed"], c["run"]), []).append(c)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=False)
    for key, rows in sorted(runs.items()):
        run = key[2] if len({k[:2] for k in runs}) == 1 else "/".join(map(str, key))
        ep = [r["epoch"] for r in rows]
        batch_chance = math.log(255)  # the training batch's chance at B = 128 (the presets')
        (line,) = axes[0].plot(ep, [batch_chance - r["train_loss"] for r in rows], label=run)
        axes[1].plot(
            ep, [r["val_nt_xent_chance"] - r["val_nt_xent"] for r in rows], color=line.get_color()
        )
    for ax, title in zip(
        axes,
        ("training pairs: ln(255) - NT-Xent", "val pairs: ln(2N - 1) - val NT-Xent"),
        strict=True,
    ):
        ax.axhline(0, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("epoch")
        ax.set_title(title, fontsize=9)
    axes[0].set_ylabel("below chance (nats)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("outs", nargs="+", type=Path, help="study or tune --out folders")
    ap.add_argument("--csv", type=Path, help="also write the rows here")
    ap.add_argument("--curves", type=Path, help="and every epoch's val score of each run here")
    ap.add_argument("--png", type=Path, help="and draw those curves against chance here")
    args = ap.parse_args()
    rows = [r for out in args.outs for r in stage1_runs(out)]
    if not rows:
        raise SystemExit(f"no Stage-1 run with a metrics.jsonl under {[str(o) for o in args.outs]}")
    print(
        "| out | seed | run | batch | steps | epochs | NT-Xent, first epoch | last epoch "
        "| chance ln(2B-1) | val NT-Xent | val chance ln(2N-1) | val top-1 | val same-label top-1 "
        "(chance) | permutation p | ceiling captured (NT-Xent) | not trained |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['out']} | {r['seed']} | {r['run']} | {r['batch_size']} | {r['steps']} "
            f"| {r['epochs']} | {r['first_loss']:.3f} | {r['last_loss']:.3f} | {r['chance']:.3f} "
            f"| {r['val_nt_xent']} | {r['val_chance']} | {r['val_top1']} "
            f"| {r['val_label_top1']} ({r['val_label_chance']}) | {r.get('val_perm_p', '')} "
            f"| {r.get('val_captured', '')} | {r['not_trained']} |"
        )
    if args.csv:
        with args.csv.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
    curves = [row for out in args.outs for row in stage1_curves(out)]
    if args.curves:
        with args.curves.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            w.writeheader()
            w.writerows(curves)
    if args.png and curves:
        plot_curves(curves, args.png)


if __name__ == "__main__":
    main()
