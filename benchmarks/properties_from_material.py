"""Hardness and roughness read from a material classifier's predictions, on world v3.

World v3's hardness and roughness are functions of the material (``material_table(k, "paired")``:
the parity of a material's appearance bit and feel bit, and that parity with the block's), so a
model that predicts the material predicts both properties too. For each material run given, this
reads the test confusion matrix its evaluation wrote (``eval.json``) and scores the predicted
material's hardness and roughness against the true material's. Nothing is re-run. Prints one
markdown row per run.

    python benchmarks/properties_from_material.py runs/tables-v3/runs/seed*/dino-material-*

It tells apart "the label is not in the pixels" from "training on the binary label does not find
it": the same world's hardness and roughness cells, trained on those labels, can be read beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from convitac.data.worlds.materials import material_table


def derived(confusion: np.ndarray, label: np.ndarray) -> float:
    """Accuracy of ``label[predicted]`` against ``label[true]`` from a material confusion matrix."""
    same = label[:, None] == label[None, :]
    return float(confusion[same].sum() / confusion.sum())


def score(run: Path) -> dict[str, float]:
    path = run / "eval.json"
    if not path.is_file():
        raise SystemExit(
            f"{path}: not found (expected a run directory that `convitac train` evaluated)"
        )
    ev = json.loads(path.read_text())
    if ev.get("task") != "material":
        raise SystemExit(f"{path}: task {ev.get('task')!r}, expected 'material'")
    confusion = np.asarray(ev["confusion"], dtype=np.float64)
    k = confusion.shape[0]
    table = material_table(k, "paired")
    names = tuple(ev["class_names"])
    if names != tuple(table.names):
        raise SystemExit(f"{path}: classes {names} are not world v3's {tuple(table.names)}")
    return {
        "material": float(np.trace(confusion) / confusion.sum()),
        "hardness": derived(confusion, table.hardness.numpy()),
        "roughness": derived(confusion, table.roughness.numpy()),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="material run directories (with eval.json)")
    args = p.parse_args(argv)
    rows = [(run, score(run)) for run in args.runs]
    print("| run | material (test) | hardness read from it | roughness read from it |")
    print("|---|---|---|---|")
    for run, s in rows:
        print(f"| {run} | {s['material']:.3f} | {s['hardness']:.3f} | {s['roughness']:.3f} |")
    if len(rows) > 1:
        mean = {k: np.mean([s[k] for _, s in rows]) for k in ("material", "hardness", "roughness")}
        print(
            f"| mean of {len(rows)} | {mean['material']:.3f} | {mean['hardness']:.3f} | {mean['roughness']:.3f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
