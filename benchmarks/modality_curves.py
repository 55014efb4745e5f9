"""Per-epoch modality use of a study's runs, per variant: the share of CEC's attention on the
touch keys (val) and the touch / vision encoder gradient-norm ratio (train), mean over seeds with
the seeds' range.

    python benchmarks/modality_curves.py OUT --csv CURVES.csv      # collect from OUT/runs
    python benchmarks/modality_curves.py --from-csv CURVES.csv --png CURVES.png

OUT is a study's ``--out``; each run directory ``OUT/runs/seed<S>/<variant>-<key prefix>`` has the
``metrics.jsonl`` that training writes (its epoch rows hold ``attention_touch`` for CEC over
``concat`` fusion and ``grad_ratio_touch_vision`` for every model with two encoders, see
``docs/training.md``). The CSV (one row per variant, seed and epoch) is what a report commits,
since run directories are not; the picture is drawn from it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from convitac.experiments.results import read_rows

FIELDS = ["variant", "seed", "epoch", "attention_touch", "grad_ratio_touch_vision", "val_accuracy"]


def collect(out: Path) -> list[dict]:
    """Every epoch row of every Stage-2 run under ``out/runs``."""
    rows = []
    for run in sorted((out / "runs").glob("seed*/*")):
        if run.name.startswith("s1-") or not (run / "metrics.jsonl").is_file():
            continue
        variant = run.name.rpartition("-")[0]
        seed = int(run.parent.name[4:])
        for line in (run / "metrics.jsonl").read_text().splitlines():
            r = json.loads(line)
            if "val_accuracy" not in r:  # a step row, not an epoch's summary
                continue
            rows.append({
                "variant": variant, "seed": seed, "epoch": int(r["epoch"]),
                "attention_touch": r.get("attention_touch"),
                "grad_ratio_touch_vision": r.get("grad_ratio_touch_vision"),
                "val_accuracy": r["val_accuracy"],
            })  # fmt: skip
    if not rows:
        raise SystemExit(f"{out}/runs: no run directory with a metrics.jsonl")
    return rows


def read_csv(path: Path) -> list[dict]:
    rows = read_rows(path)
    for r in rows:  # a column of whole numbers reads as ints: the curves are floats
        for k in FIELDS[3:]:
            r[k] = float(r[k]) if r.get(k) is not None else None
    return rows


def curves(rows: list[dict], key: str) -> dict[str, list[tuple[int, float, float, float]]]:
    """Per variant: (epoch, mean, min, max) over the seeds that recorded ``key`` that epoch."""
    out: dict[str, list[tuple[int, float, float, float]]] = {}
    for v in dict.fromkeys(r["variant"] for r in rows):
        points = []
        for e in sorted({r["epoch"] for r in rows if r["variant"] == v}):
            xs = [r[key] for r in rows if r["variant"] == v and r["epoch"] == e]
            xs = [x for x in xs if x is not None and not math.isnan(x)]
            if xs:
                points.append((e, sum(xs) / len(xs), min(xs), max(xs)))
        if points:
            out[v] = points
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=110)
    seeds = len({r["seed"] for r in rows})
    # one colour per variant in both panels (a variant missing from one panel, e.g. `no_cec`
    # without CEC's attention, would otherwise shift the others' colours there)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colour = {v: cycle[i % len(cycle)] for i, v in enumerate(sorted({r["variant"] for r in rows}))}
    panels = (
        ("attention_touch", "CEC attention on the touch keys (val)", False),
        ("grad_ratio_touch_vision", "gradient norm, touch / vision encoder (train)", True),
    )
    for ax, (key, title, log) in zip(axes, panels, strict=True):
        for v, pts in curves(rows, key).items():
            e = [p[0] + 1 for p in pts]
            ax.plot(e, [p[1] for p in pts], label=v, lw=1.4, color=colour[v])
            ax.fill_between(e, [p[2] for p in pts], [p[3] for p in pts], alpha=0.12,
                            color=colour[v])  # fmt: skip
        if log:
            ax.set_yscale("log")
            ax.axhline(1.0, color="k", lw=0.6)
        ax.set_xlabel("epoch")
        ax.set_title(f"{title}: mean over {seeds} seeds, their range", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, nargs="?", help="a study's --out (reads OUT/runs)")
    ap.add_argument("--csv", type=Path, default=None, help="write the collected epoch rows here")
    ap.add_argument("--from-csv", type=Path, default=None, help="read the rows from this CSV")
    ap.add_argument("--png", type=Path, default=None, help="draw the curves here")
    args = ap.parse_args()
    if (args.out is None) == (args.from_csv is None):
        ap.error("give a study's OUT or --from-csv CSV (one of them)")
    rows = read_csv(args.from_csv) if args.from_csv else collect(args.out)
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
    if args.png:
        plot(rows, args.png)
    att, grad = curves(rows, "attention_touch"), curves(rows, "grad_ratio_touch_vision")

    def at(pts: list[tuple[int, float, float, float]], epoch: int) -> str:
        return next((f"{p[1]:.2f}" for p in pts if p[0] == epoch - 1), "-")

    last = max(r["epoch"] for r in rows) + 1
    print(
        f"| variant | touch attention (val), epoch 1 / 10 / {last} "
        f"| grad ratio touch/vision, epoch 1 / 10 / {last} |"
    )
    print("|---|---|---|")
    for v in dict.fromkeys(r["variant"] for r in rows):
        a = " / ".join(at(att[v], e) for e in (1, 10, last)) if v in att else "-"
        g = " / ".join(at(grad[v], e) for e in (1, 10, last)) if v in grad else "-"
        print(f"| {v} | {a} | {g} |")


if __name__ == "__main__":
    main()
