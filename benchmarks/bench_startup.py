"""Process start to first answer: ``convitac --help``, and ``convitac predict`` on one sample under
each runtime, each a fresh process, in one run of this script.

    python benchmarks/bench_startup.py [RUN] [--repeats 5]

RUN is a trained run or export directory; without one, a 1-epoch model of the demo preset's size
(convitac_micro, 64 px, 3+3 frames, no CEC) is trained into a temporary directory and exported to
ONNX first (not timed). Each command runs ``--repeats`` times, interleaved; the table gives the
median wall time with min-max and the ratio against ``predict --runtime torch``. The ONNX Runtime
path imports no torch (``tests/deploy/test_live.py`` checks it through ``sys.modules``).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image


def _model(tmp: Path) -> Path:
    from convitac.cli import main

    args = ["train", "--config", "demo", "--model.conditioning", "none", "--train.epochs", "1",
            "--synthetic.num_samples", "256", "--synthetic.num_objects", "32",
            "--run.out_dir", str(tmp), "--run.name", "m", "--run.progress", "false"]  # fmt: skip
    assert main(args) == 0
    assert main(["export", str(tmp / "m"), "--format", "onnx"]) == 0
    return tmp / "m"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    exe = str(Path(sys.executable).with_name("convitac"))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run = Path(args.run) if args.run else _model(tmp)
        import json

        spec = json.loads(
            ((run / "export") if (run / "export").is_dir() else run)
            .joinpath("config.json")
            .read_text()
        )
        size = int(spec["input"]["image_size"])
        n_v, n_t = int(spec["input"]["vision_frames"]), int(spec["input"]["touch_frames"])
        rng = np.random.default_rng(0)
        frames = []
        for i in range(n_v + n_t):
            p = tmp / f"f{i}.png"
            Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)).save(p)
            frames.append(str(p))
        sample = ["--vision", *frames[:n_v], "--touch", *frames[n_v:]]
        commands = {
            "convitac --help": [exe, "--help"],
            "predict, torch": [exe, "predict", str(run), "--runtime", "torch", *sample],
            "predict, onnxruntime": [exe, "predict", str(run), "--runtime", "onnxruntime", *sample],
        }
        times: dict[str, list[float]] = {k: [] for k in commands}
        for _ in range(args.repeats):
            for name, cmd in commands.items():
                t0 = time.perf_counter()
                res = subprocess.run(cmd, capture_output=True, text=True)
                times[name].append(time.perf_counter() - t0)
                if res.returncode != 0:
                    raise SystemExit(f"{name} failed: {res.stderr[-1000:]}")
    ref = statistics.median(times["predict, torch"])
    print(f"process start to first answer, {args.repeats} runs each, interleaved; model {spec['name']} "
          f"at {size} px, {n_v}+{n_t} frames")  # fmt: skip
    print("| command | wall s (median) | min-max | vs predict, torch |")
    print("|---|---|---|---|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| {name} | {med:.3f} | {min(ts):.3f}-{max(ts):.3f} | {med / ref:.2f}x |")


if __name__ == "__main__":
    main()
