"""An independent check that the synthetic world needs both modalities.

Reads a world written by ``convitac data synth`` (the folder format) with PIL and the csv module
only, and trains a small plain CNN (4 conv blocks per modality; no convitac model code) on the
camera frames alone, the tactile frames alone, and both. The epoch is chosen on val; test is
scored once. Prints one table row per input.

    convitac data synth --out /tmp/world --synthetic.num_samples 4000
    python benchmarks/probe_modalities.py /tmp/world --epochs 12
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn


def load(root: Path) -> dict[str, dict[str, np.ndarray]]:
    rows = list(csv.DictReader((root / "manifest.csv").open()))
    out: dict[str, dict[str, list]] = {}
    for r in rows:
        d = out.setdefault(r["split"], {"vision": [], "touch": [], "y": []})
        for mod in ("vision", "touch"):
            frames = [np.asarray(Image.open(root / p).convert("RGB")) for p in r[mod].split(";")]
            d[mod].append(np.concatenate(frames, axis=2).transpose(2, 0, 1))  # (N*3, H, W)
        d["y"].append(int(r["material"]))
    return {s: {k: np.stack(v) for k, v in d.items()} for s, d in out.items()}


def trunk(channels: int, width: int = 32) -> nn.Sequential:
    layers: list[nn.Module] = []
    c = channels
    for i in range(4):
        w = width * 2 ** min(i, 2)
        layers += [nn.Conv2d(c, w, 3, padding=1), nn.BatchNorm2d(w), nn.ReLU(), nn.MaxPool2d(2)]
        c = w
    return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())


class Probe(nn.Module):
    def __init__(self, inputs: tuple[str, ...], channels: dict[str, int], classes: int) -> None:
        super().__init__()
        self.inputs = inputs
        self.trunks = nn.ModuleDict({m: trunk(channels[m]) for m in inputs})
        self.fc = nn.Linear(128 * len(inputs), classes)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.fc(torch.cat([self.trunks[m](batch[m]) for m in self.inputs], 1))


def accuracy(model: Probe, d: dict[str, np.ndarray]) -> float:
    model.eval()
    hits = 0
    with torch.no_grad():
        for i in range(0, len(d["y"]), 256):
            b = {m: torch.from_numpy(d[m][i : i + 256]).float() / 255 for m in model.inputs}
            hits += int((model(b).argmax(1).numpy() == d["y"][i : i + 256]).sum())
    return hits / len(d["y"])


def run(data, inputs: tuple[str, ...], epochs: int, seed: int) -> dict[str, float]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    train = data["train"]
    classes = int(max(d["y"].max() for d in data.values())) + 1
    model = Probe(inputs, {m: train[m].shape[1] for m in inputs}, classes)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    best = (-1.0, 0.0, 0)
    for epoch in range(epochs):
        model.train()
        order = rng.permutation(len(train["y"]))
        for i in range(0, len(order) - 63, 64):
            idx = order[i : i + 64]
            b = {m: torch.from_numpy(train[m][idx]).float() / 255 for m in inputs}
            loss = F.cross_entropy(model(b), torch.from_numpy(train["y"][idx]))
            opt.zero_grad()
            loss.backward()
            opt.step()
        val = accuracy(model, data["val"])
        if val > best[0]:  # the epoch is chosen on val; test is read at that epoch only
            best = (val, accuracy(model, data["test"]), epoch)
    return {"val": best[0], "test": best[1], "epoch": best[2]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="a folder-format world (convitac data synth --out)")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    data = load(args.root)
    counts = ", ".join(f"{split} {len(d['y'])}" for split, d in data.items())
    print(f"loaded {counts} samples in {time.perf_counter() - t0:.0f}s")
    print("| input | best val acc | test acc at that epoch | epoch | s |\n|---|---|---|---|---|")
    for inputs in (("vision",), ("touch",), ("vision", "touch")):
        t0 = time.perf_counter()
        r = run(data, inputs, args.epochs, args.seed)
        print(
            f"| {' + '.join(inputs)} | {r['val']:.3f} | {r['test']:.3f} | {r['epoch'] + 1} | "
            f"{time.perf_counter() - t0:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
