"""Best-epoch distributions of committed results: which cells trained, and how far.

Reads every ``results.csv`` (study) and ``table_*.csv`` (tables) under the given directories and
prints, per directory and model family, the cells (each cell key once), how many did not train
(best val epoch in the first 10% of the epochs run, :func:`convitac.experiments.stats.
not_trained`), the best epoch's quartiles and the epochs run, as a Markdown table::

    python benchmarks/best_epochs.py docs/results/*/
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path
from typing import Any

from convitac.experiments.results import read_rows
from convitac.experiments.stats import not_trained


def family(row: dict[str, Any]) -> str:
    """A row's family: the study variant, or the table row's name without its control suffix."""
    if "variant" in row:
        return row["variant"]
    name = row["row"]
    probes = ("VT CMC", "SSVTP", "MViTac")
    if "random frozen trunk" in name:
        return "probe, random trunk"
    if name in probes:
        return "probe (SSL baseline)"
    if name in ("STAM", "VTFSA", "Calandra et al."):
        return name
    return "ConViTac family"


def cells(folder: Path) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for f in sorted([*folder.glob("results.csv"), *folder.glob("table_*.csv")]):
        for r in read_rows(f):
            if r.get("best_epoch") is not None and r.get("epochs_run") is not None:
                out.setdefault(r.get("cell") or f"{f}:{len(out)}", r)
    return out


def quartiles(xs: list[float]) -> str:
    if len(xs) < 2:
        return ", ".join(f"{x:.0f}" for x in xs)
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return f"{q[0]:.0f} / {statistics.median(xs):.0f} / {q[2]:.0f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path)
    args = p.parse_args()
    print(
        "| results | family | cells | not trained | best epoch (1-based) q1 / median / q3 | "
        "epochs run min-max |"
    )
    print("|---|---|---|---|---|---|")
    for folder in args.folders:
        rows = cells(folder)
        if not rows:
            continue
        by: dict[str, list[dict[str, Any]]] = {}
        for r in rows.values():
            by.setdefault(family(r), []).append(r)
        for fam, rs in sorted(by.items()):
            best = [float(r["best_epoch"]) + 1 for r in rs]
            run = [float(r["epochs_run"]) for r in rs]
            bad = sum(not_trained(r["best_epoch"], r["epochs_run"]) for r in rs)
            print(
                f"| `{folder.name}` | {fam} | {len(rs)} | {bad} | {quartiles(best)} | "
                f"{min(run):.0f}-{max(run):.0f} |"
            )


if __name__ == "__main__":
    main()
