"""Batch-1 latency of a trained model in PyTorch and in ONNX Runtime, same process, same input.

    python benchmarks/bench_predict.py MODEL_DIR [MODEL_DIR ...]

MODEL_DIR is a run or export directory (e.g. the demo's runs/demo/train-material-cec). For each:
median and interquartile range of the model call at batch 1 (normalised float inputs; decoding
excluded) over interleaved repeats, PyTorch eager fp32 against ONNX Runtime's CPU provider, and
the ratio; also the Predictor's end-to-end call on uint8 frames (conversion included).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from convitac.deploy.onnx import export_onnx, onnx_parity
from convitac.deploy.predict import Predictor


def _quartiles(xs: list[float]) -> tuple[float, float, float]:
    q = statistics.quantiles(xs, n=4)
    return q[0], statistics.median(xs), q[2]


def bench(path: str, repeats: int = 200) -> dict[str, float]:
    import onnxruntime as ort

    pred = Predictor.from_pretrained(path)
    model, spec = pred.model, pred.spec
    s, nv, nt = pred.image_size, pred.vision_frames, pred.touch_frames
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = export_onnx(model, spec, Path(tmp) / "model.onnx")
        diff = onnx_parity(model, onnx_path, batch=1)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = torch.get_num_threads()
        sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    v, t = torch.randn(1, nv, 3, s, s), torch.randn(1, nt, 3, s, s)
    feeds = {"vision": v.numpy(), "touch": t.numpy()}
    frames_v = np.random.default_rng(0).integers(0, 255, (nv, s, s, 3), dtype=np.uint8)
    frames_t = np.random.default_rng(1).integers(0, 255, (nt, s, s, 3), dtype=np.uint8)
    times: dict[str, list[float]] = {"torch": [], "onnxruntime": [], "predictor": []}
    with torch.no_grad():
        for _ in range(10):  # warm-up
            model(v, t)
            sess.run(None, feeds)
        for _ in range(repeats):  # interleaved, so drift on a shared machine hits both alike
            t0 = time.perf_counter()
            model(v, t)
            t1 = time.perf_counter()
            sess.run(None, feeds)
            t2 = time.perf_counter()
            pred(frames_v, frames_t)
            t3 = time.perf_counter()
            times["torch"].append(t1 - t0)
            times["onnxruntime"].append(t2 - t1)
            times["predictor"].append(t3 - t2)
    out = {"max_abs_diff": diff}
    for k, xs in times.items():
        lo, med, hi = _quartiles(xs)
        out[k] = med * 1e3
        out[f"{k}_iqr"] = (hi - lo) * 1e3
    return out


def main() -> None:
    paths = sys.argv[1:] or ["runs/demo/train-material-cec", "runs/demo/train-material-no_cec"]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch 1, median (IQR) ms")
    print(
        "| model | PyTorch ms | ONNX Runtime ms | PyTorch / ORT | Predictor ms (uint8 in) | max abs logit diff |"
    )
    print("|---|---|---|---|---|---|")
    for p in paths:
        r = bench(p)
        print(
            f"| {p} | {r['torch']:.2f} ({r['torch_iqr']:.2f}) | {r['onnxruntime']:.2f} "
            f"({r['onnxruntime_iqr']:.2f}) | {r['torch'] / r['onnxruntime']:.2f} | "
            f"{r['predictor']:.2f} ({r['predictor_iqr']:.2f}) | {r['max_abs_diff']:.1e} |"
        )


if __name__ == "__main__":
    main()
