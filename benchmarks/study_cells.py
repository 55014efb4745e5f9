"""The finished cells of a study that has not finished (or has), per variant and seed: val and test
accuracy, each modality's swap loss on val and on test, and the best epoch.

    python benchmarks/study_cells.py OUT [--runs RUNS] [--decide REFERENCE BASELINE]

OUT is a study's ``--out`` (its ``cells/*.json``); the variant and seed of each cell come from its
run directory's name, ``RUNS/seed<S>/<variant>-<key prefix>`` (RUNS defaults to ``OUT/runs``; a
committed copy keeps them in ``runs.txt``, one ``seed<S>/<variant>-<prefix>`` a line). A
"swap loss" is accuracy with the true pairs minus accuracy with that modality's frames taken from
another sample of the split (the reliance the study records): the larger, the more the model reads
that modality. Rerunning the study's own command finishes the missing cells and writes its full
report; this script reads what is there without training anything.

``--decide no_cec cec`` applies the "modality use" issue's rule to the means over seeds (on val
only): a remedy (every variant but the two named) *keeps touch* when its mean val touch swap loss
is at least REFERENCE's; of those, the one with the best mean val accuracy wins if it is ahead of
BASELINE (the unremedied model) there too; otherwise no remedy is chosen. It names the seeds each
mean rests on, so a decision over unequal seeds shows.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def cells(out: Path, runs: Path | None) -> list[dict]:
    names = (
        [line.strip() for line in (out / "runs.txt").read_text().splitlines() if line.strip()]
        if (out / "runs.txt").is_file() and runs is None
        else [f"{p.parent.name}/{p.name}" for p in sorted((runs or out / "runs").glob("seed*/*"))]
    )
    where = {}
    for name in names:
        seed, run = name.split("/")
        variant, _, prefix = run.rpartition("-")
        if variant and not run.startswith("s1-"):
            where[prefix] = (int(seed[4:]), variant)
    rows = []
    for f in sorted((out / "cells").glob("*.json")):
        d = json.loads(f.read_text())
        if d.get("kind") != "train":
            continue
        seed, variant = where.get(d["cell"][:8], (d.get("seed"), "?"))
        rows.append({**d, "seed": seed, "variant": variant})
    return rows


def swap_loss(r: dict, split: str, modality: str) -> str:
    """Accuracy on ``split`` minus accuracy with ``modality`` swapped, or ``-`` if not recorded."""
    swapped = r.get(f"{'val_' if split == 'val' else ''}{modality}_swapped_accuracy")
    return "-" if swapped is None else f"{r[f'{split}_accuracy'] - swapped:+.3f}"


def means(rows: list[dict]) -> dict[str, dict]:
    """Per variant: the seeds, the mean val accuracy and the mean val touch swap loss."""
    out = {}
    for v in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == v]
        swap = [r["val_accuracy"] - r["val_touch_swapped_accuracy"] for r in mine
                if r.get("val_touch_swapped_accuracy") is not None]  # fmt: skip
        out[v] = {
            "seeds": sorted(r["seed"] for r in mine),
            "val": statistics.mean(r["val_accuracy"] for r in mine),
            "touch_swap": statistics.mean(swap) if swap else float("nan"),
        }
    return out


def decide(rows: list[dict], reference: str, baseline: str) -> tuple[str | None, list[str]]:
    """The remedy the rule picks (or ``None``) and the lines that say why."""
    m = means(rows)
    for name in (reference, baseline):
        if name not in m:
            raise SystemExit(f"--decide: no cells of variant {name!r} (variants: {', '.join(m)})")
    bar = m[reference]["touch_swap"]
    lines = [
        f"the bar: {reference}'s mean val touch swap loss {bar:+.3f} (seeds {m[reference]['seeds']})"
    ]
    keeps = []
    for v, e in m.items():
        if v in (reference, baseline):
            continue
        ok = e["touch_swap"] >= bar
        keeps += [v] if ok else []
        lines.append(
            f"{v}: touch swap {e['touch_swap']:+.3f} ({'keeps' if ok else 'below the bar'}), "
            f"val {e['val']:.3f}, seeds {e['seeds']}"
        )
    best = max(keeps, key=lambda v: m[v]["val"], default=None)
    if best is not None and m[best]["val"] <= m[baseline]["val"]:
        lines.append(
            f"{best} keeps touch but its val is not ahead of {baseline}'s ({m[baseline]['val']:.3f})"
        )
        best = None
    lines.append(f"decision: {best or 'no remedy'}")
    return best, lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--runs", type=Path, default=None)
    ap.add_argument("--decide", nargs=2, metavar=("REFERENCE", "BASELINE"), default=None)
    args = ap.parse_args()
    rows = cells(args.out, args.runs)
    order = list(dict.fromkeys(r["variant"] for r in sorted(rows, key=lambda r: r["seed"])))
    print("| variant | seed | val acc | test acc | val: touch swap loss | val: vision swap loss "
          "| test: touch swap loss | best epoch / run |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for v in order:
        for r in sorted((r for r in rows if r["variant"] == v), key=lambda r: r["seed"]):
            print(
                f"| {v} | {r['seed']} | {r['val_accuracy']:.3f} | {r['test_accuracy']:.3f} | "
                f"{swap_loss(r, 'val', 'touch')} | {swap_loss(r, 'val', 'vision')} | "
                f"{swap_loss(r, 'test', 'touch')} | "
                f"{r['best_epoch'] + 1}/{r['epochs_run']} |"
            )
    print()
    print("| variant | seeds | mean val acc | mean val touch swap loss |")
    print("|---|---|---|---|")
    m = means(rows)
    for v in order:
        e = m[v]
        print(f"| {v} | {len(e['seeds'])} | {e['val']:.3f} | {e['touch_swap']:+.3f} |")
    if args.decide:
        print()
        for line in decide(rows, *args.decide)[1]:
            print(f"- {line}")


if __name__ == "__main__":
    main()
