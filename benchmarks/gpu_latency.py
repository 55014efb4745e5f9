"""Batch-1 inference latency of ConViTac, with and without CEC, under PyTorch (fp32 and bf16) and
ONNX Runtime, in one process; ratios against PyTorch fp32 of the same model.

    python benchmarks/gpu_latency.py [--device cuda] [--model convitac_small] [--image-size 224]

ONNX Runtime runs with the CUDA provider when the device is cuda and the installed onnxruntime has
it (``onnxruntime-gpu``); otherwise with the CPU provider, and the table says which provider ran.
Random weights: latency does not depend on them. Variants are measured interleaved (repeat after
repeat), warm-up excluded; medians with min-max.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from convitac.deploy.onnx import export_onnx
from convitac.models import create_model


def _torch_call(model: Any, v: torch.Tensor, t: torch.Tensor, bf16: bool) -> Any:
    def run() -> float:
        with torch.no_grad(), torch.autocast(v.device.type, torch.bfloat16, enabled=bf16):
            if v.device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model(v, t)
            if v.device.type == "cuda":
                torch.cuda.synchronize()
        return time.perf_counter() - t0

    return run


def _ort_call(path: Path, v: np.ndarray, t: np.ndarray, device: str) -> tuple[Any, str]:
    import onnxruntime as ort

    wanted = ["CPUExecutionProvider"]
    if device == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
        wanted.insert(0, "CUDAExecutionProvider")
    session = ort.InferenceSession(str(path), providers=wanted)

    def run() -> float:
        t0 = time.perf_counter()
        session.run(None, {"vision": v, "touch": t})
        return time.perf_counter() - t0

    return run, session.get_providers()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--model", default="convitac_small")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    args = ap.parse_args()
    dev = torch.device(args.device)
    s, n = args.image_size, args.frames
    calls: dict[tuple[str, str], Any] = {}
    providers: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for cond in ("none", "both"):
            torch.manual_seed(0)
            kw = dict(num_classes=20, img_size=s, vision_frames=n, touch_frames=n)
            model = create_model(args.model, conditioning=cond, **kw).eval()
            path = export_onnx(model, {"kwargs": kw}, Path(tmp) / f"{cond}.onnx")
            g = torch.Generator().manual_seed(1)
            v, t = (torch.randn(1, n, 3, s, s, generator=g) for _ in range(2))
            name = "ConViTac" if cond == "both" else "no CEC"
            calls[name, "onnxruntime"], providers[name] = _ort_call(
                path, v.numpy(), t.numpy(), dev.type
            )
            model = model.to(dev)
            calls[name, "torch fp32"] = _torch_call(model, v.to(dev), t.to(dev), False)
            calls[name, "torch bf16"] = _torch_call(model, v.to(dev), t.to(dev), True)
        for run in calls.values():
            for _ in range(args.warmup):
                run()
        times: dict[tuple[str, str], list[float]] = {k: [] for k in calls}
        for _ in range(args.repeats):
            for k, run in calls.items():
                times[k].append(run())
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU"
    print(f"{args.model}, {s} px, {n}+{n} frames, batch 1, {name}, torch {torch.__version__}")
    print("| model | runtime | provider | latency ms (median) | min-max | vs torch fp32 |")
    print("|---|---|---|---|---|---|")
    for (model_name, runtime), ts in times.items():
        med = 1000 * statistics.median(ts)
        ref = 1000 * statistics.median(times[model_name, "torch fp32"])
        prov = providers[model_name] if runtime == "onnxruntime" else dev.type
        print(
            f"| {model_name} | {runtime} | {prov} | {med:.2f} | {1000 * min(ts):.2f}-"
            f"{1000 * max(ts):.2f} | {ref / med:.2f}x |"
        )


if __name__ == "__main__":
    main()
