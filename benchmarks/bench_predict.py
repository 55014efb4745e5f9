"""Latency and accuracy of a trained model under each runtime and precision, in one process.

    python benchmarks/bench_predict.py RUN_DIR [RUN_DIR ...] [--batches 1 8 32] [--repeats 100]

RUN_DIR is a run directory (its export and its config name the data). For each model, the
options a user can pick with ``convitac predict --runtime --precision`` (torch fp32 / bf16 / int8,
ONNX Runtime fp32 / int8): median and interquartile range of the model call (normalised float
inputs, the same batch for every option; decoding excluded) over interleaved repeats, the ratio
to torch fp32 at each batch size, the largest logit difference from torch fp32, and the
accuracy on the run's val split with its difference from torch fp32 (the cost of the option).
The ONNX graph is written into a temporary copy of the export.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from convitac.config import build_config
from convitac.data.preprocess import model_inputs
from convitac.deploy.onnx import export_onnx
from convitac.deploy.predict import Predictor
from convitac.engine.saved import data_for_model, model_path

OPTIONS = [
    ("torch", "fp32"),
    ("torch", "bf16"),
    ("torch", "int8"),
    ("onnxruntime", "fp32"),
    ("onnxruntime", "int8"),
]


def _median_iqr(xs: list[float]) -> tuple[float, float]:
    q = statistics.quantiles(xs, n=4)
    return statistics.median(xs), q[2] - q[0]


def val_inputs(run: Path, ref: Predictor) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """The run's val split as normalised model inputs and labels."""
    cfg = build_config(None, {})
    splits = data_for_model(run, cfg, ref.task, "val", {}, False, ref.spec)
    ds = splits["val"]
    idx = range(len(ds))
    v = torch.stack([torch.as_tensor(ds[i]["vision"]) for i in idx])
    t = torch.stack([torch.as_tensor(ds[i]["touch"]) for i in idx])
    y = np.array([int(ds[i]["labels"][ref.task]) for i in idx])
    return model_inputs(ref.model, v, "vision"), model_inputs(ref.model, t, "touch"), y


@torch.no_grad()
def accuracy(p: Predictor, v: torch.Tensor, t: torch.Tensor, y: np.ndarray) -> float:
    pred = torch.cat([p.logits(v[i : i + 64], t[i : i + 64]) for i in range(0, len(v), 64)])
    return float((pred.argmax(1).numpy() == y).mean())


@torch.no_grad()
def bench(run: str, batches: list[int], repeats: int) -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory() as tmp:
        export = Path(tmp) / "export"
        shutil.copytree(model_path(Path(run)), export)
        ref = Predictor.from_pretrained(export, runtime="torch")
        export_onnx(ref.model, ref.spec, export / "model.onnx")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's int8 kernels warn of their deprecation
            preds = {
                o: Predictor.from_pretrained(export, runtime=o[0], precision=o[1]) for o in OPTIONS
            }
        v_val, t_val, y = val_inputs(Path(run), ref)
        rows = []
        base_logits = torch.cat(
            [ref.logits(v_val[i : i + 64], t_val[i : i + 64]) for i in range(0, len(v_val), 64)]
        )
        for o, p in preds.items():
            got = torch.cat(
                [p.logits(v_val[i : i + 64], t_val[i : i + 64]) for i in range(0, len(v_val), 64)]
            )
            rows.append(
                {
                    "option": o,
                    "val_acc": float((got.argmax(1).numpy() == y).mean()),
                    "max_diff": float((got - base_logits).abs().max()),
                    "n_val": len(y),
                }
            )
        s, nv, nt = ref.image_size, ref.vision_frames, ref.touch_frames
        for b in batches:
            v, t = torch.randn(b, nv, 3, s, s), torch.randn(b, nt, 3, s, s)
            times: dict[Any, list[float]] = {o: [] for o in OPTIONS}
            for p in preds.values():  # warm-up
                for _ in range(3):
                    p.logits(v, t)
            for _ in range(repeats):  # interleaved: drift on a shared machine hits all alike
                for o, p in preds.items():
                    t0 = time.perf_counter()
                    p.logits(v, t)
                    times[o].append(time.perf_counter() - t0)
            for row in rows:
                med, iqr = _median_iqr(times[row["option"]])
                row[f"b{b}"] = med * 1e3
                row[f"b{b}_iqr"] = iqr * 1e3
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 8, 32])
    ap.add_argument("--repeats", type=int, default=100)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; median (IQR) ms per call")
    for run in args.runs:
        rows = bench(run, args.batches, args.repeats)
        base = rows[0]
        print(f"\n{run} (val n={base['n_val']})\n")
        head = " | ".join(f"batch {b} ms | speed-up" for b in args.batches)
        print(f"| runtime | precision | {head} | val acc | val acc diff | max logit diff |")
        print("|---|---|" + "---|---|" * len(args.batches) + "---|---|---|")
        for r in rows:
            cells = " | ".join(
                f"{r[f'b{b}']:.2f} ({r[f'b{b}_iqr']:.2f}) | {base[f'b{b}'] / r[f'b{b}']:.2f}"
                for b in args.batches
            )
            print(
                f"| {r['option'][0]} | {r['option'][1]} | {cells} | {r['val_acc']:.3f} | "
                f"{r['val_acc'] - base['val_acc']:+.3f} | {r['max_diff']:.1e} |"
            )


if __name__ == "__main__":
    main()
