"""Which modality a trained model reads: test accuracy with each modality taken from another sample.

For every run directory given, scores the test split three ways: as recorded (the true pairs),
with the tactile frames of every sample replaced by another test sample's (a derangement, the same
for every run), and with the camera frames replaced the same way. A model that reads both
modalities loses accuracy either way; one that reads only vision keeps its accuracy when touch is
swapped, and the reverse. Prints one markdown row per run.

    python benchmarks/modality_reliance.py runs/study/runs/seed0/no_cec-* runs/study/runs/seed0/cec-*

Each run is rebuilt from its ``config.yaml`` (the world, split and seed it was trained on) and its
``export/``; nothing is retrained.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import convitac
from convitac.config import Config
from convitac.engine.saved import data_for_model, run_config
from convitac.explain.scores import derangement


def test_batch(run: Path) -> tuple[dict, np.ndarray]:
    """The whole test split of the data ``run`` was trained on, as one batch, and its labels."""
    task = run_config(run)["data"]["task"]
    test = data_for_model(run, Config(), task, "test", {}, explicit_config=False)["test"]
    batch = test.get_batch(np.arange(len(test)))
    return batch, batch["labels"][task].numpy()


def scores(run: Path, seed: int) -> dict[str, float]:
    batch, y = test_batch(run)
    vision, touch = batch["vision"].numpy(), batch["touch"].numpy()
    other = derangement(len(y), seed=seed)
    predictor = convitac.Predictor.from_pretrained(run, runtime="torch")
    out = {}
    for name, (v, t) in {
        "true pairs": (vision, touch),
        "touch from another sample": (vision, touch[other]),
        "vision from another sample": (vision[other], touch),
    }.items():
        preds = []
        for i in range(0, len(y), 64):
            preds += [p.label for p in predictor.predict_batch(v[i : i + 64], t[i : i + 64])]
        out[name] = float(np.mean(np.asarray(preds) == y))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="training run directories (with export/)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the derangement")
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    cols = ["true pairs", "touch from another sample", "vision from another sample"]
    print("| run | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for run in args.runs:
        s = scores(run, args.seed)
        print(f"| {run.parent.name}/{run.name} | " + " | ".join(f"{s[c]:.3f}" for c in cols) + " |")


if __name__ == "__main__":
    main()
