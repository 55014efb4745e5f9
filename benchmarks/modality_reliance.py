"""Which modality a trained model reads: test accuracy with each modality taken from another
sample, or replaced by its mean frame (:func:`convitac.engine.modality.reliance`).

For every run directory given, rebuilds the test split from the run's ``config.yaml`` (the world,
split and seed it was trained on), loads its ``export/`` and scores it as recorded and with each
modality changed; nothing is retrained. Prints one Markdown row per run::

    python benchmarks/modality_reliance.py runs/study/runs/seed0/no_cec-* runs/study/runs/seed0/cec-*

Runs trained since this measure landed carry the same numbers in ``eval.json`` (``reliance``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from convitac.config import Config
from convitac.engine.checkpoint import load_model_and_spec
from convitac.engine.modality import reliance
from convitac.engine.saved import data_for_model, model_path, run_config

COLUMNS = {
    "true": "true pairs",
    "touch_swapped": "touch from another sample",
    "vision_swapped": "vision from another sample",
    "touch_mean": "touch: mean frame",
    "vision_mean": "vision: mean frame",
}


def scores(run: Path, seed: int) -> dict[str, float]:
    task = run_config(run)["data"]["task"]
    test = data_for_model(run, Config(), task, "test", {}, explicit_config=False)["test"]
    model, spec = load_model_and_spec(model_path(run))
    rel = reliance(model, test, task, spec["num_classes"], "cpu", None, seed)
    return {k: rel[k]["accuracy"] for k in COLUMNS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="training run directories (with export/)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the derangement")
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    print("| run | " + " | ".join(COLUMNS.values()) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for run in args.runs:
        s = scores(run, args.seed)
        print(
            f"| {run.parent.name}/{run.name} | " + " | ".join(f"{s[c]:.3f}" for c in COLUMNS) + " |"
        )


if __name__ == "__main__":
    main()
