"""Process start to first answer: ``convitac --help`` and ``convitac predict`` under each runtime
on each input form (one sample's frames, a manifest, a video pair, live file sources), each a
fresh process, in one run of this script; beside each, whether the process imported torch.

    python benchmarks/bench_startup.py [RUN] [--repeats 5] [--before SRC]

RUN is a trained run or export directory; without one, a 1-epoch model of the demo preset's size
(convitac_micro, 64 px, 3+3 frames, no CEC) is trained into a temporary directory and exported to
ONNX first (not timed). The manifest and the videos come from ``convitac data synth --videos`` at
the model's size and frame counts, without labels (``--samples`` rows; the videos show the test
split). Each command runs ``--repeats`` times, interleaved; the table gives the median wall time
with min-max and the ratio against ``predict --runtime torch``. ``python -c "import torch"`` is
timed too: the floor of any command that needs torch on this machine.

``--before SRC`` also times every command with the package at SRC (a ``src`` folder of another
version, e.g. ``git archive HEAD | tar -x -C /tmp/old`` and ``--before /tmp/old/src``), in the
same interleaved rounds, for a before/after table on one machine under one load.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Runs the CLI in this process, then says on stderr whether torch was imported.
WRAPPER = """
import sys
from convitac.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:
    code = e.code
loaded = any(m == "torch" or m.startswith("torch.") for m in sys.modules)
print("BENCH-TORCH" if loaded else "BENCH-NO-TORCH", file=sys.stderr)
sys.exit(code)
"""


def _cli(args: list[str]) -> None:
    from convitac.cli import main

    if main(args) != 0:
        raise SystemExit(f"convitac {' '.join(args)} failed")


def _model(tmp: Path) -> Path:
    _cli(["train", "--config", "demo", "--model.conditioning", "none", "--train.epochs", "1",
          "--synthetic.num_samples", "256", "--synthetic.num_objects", "32",
          "--run.out_dir", str(tmp), "--run.name", "m", "--run.progress", "false"])  # fmt: skip
    _cli(["export", str(tmp / "m"), "--format", "onnx"])
    return tmp / "m"


def _inputs(tmp: Path, spec: dict, samples: int) -> dict[str, list[str]]:
    """One sample's frames, a label-free manifest of ``samples`` rows and a video pair, at the
    model's image size and frame counts."""
    size = int(spec["input"]["image_size"])
    n_v, n_t = int(spec["input"]["vision_frames"]), int(spec["input"]["touch_frames"])
    world = tmp / "world"
    _cli(["data", "synth", "--out", str(world), "--videos", "--data.image_size", str(size),
          "--data.vision_frames", str(n_v), "--data.touch_frames", str(n_t),
          "--synthetic.num_samples", str(samples), "--synthetic.num_objects", "32"])  # fmt: skip
    with (world / "manifest.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    manifest = world / "predict.csv"  # no label columns: any model's classes will do
    with manifest.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["split", "group", "vision", "touch"])
        w.writeheader()
        w.writerows({k: r[k] for k in ("split", "group", "vision", "touch")} for r in rows)
    first = rows[0]
    vision = [str(world / p) for p in first["vision"].split(";")]
    touch = [str(world / p) for p in first["touch"].split(";")]
    videos = [str(world / "vision.mp4"), str(world / "touch.mp4")]
    return {
        "one sample": ["--vision", *vision, "--touch", *touch],
        f"manifest, {len(rows)} rows": ["--manifest", str(manifest)],
        "video pair": ["--vision-video", videos[0], "--touch-video", videos[1]],
        "live, file sources": ["--live", "--vision-source", videos[0], "--touch-source",
                               videos[1], "--no-pace", "--out", str(tmp / "live.jsonl")],
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=64, help="manifest rows")
    ap.add_argument("--before", default=None, help="a src folder of the version to compare with")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run = Path(args.run) if args.run else _model(tmp)
        export = (run / "export") if (run / "export").is_dir() else run
        spec = json.loads((export / "config.json").read_text())
        forms = _inputs(tmp, spec, args.samples)
        py = [sys.executable, "-c", WRAPPER]
        commands: dict[str, list[str]] = {
            'python -c "import torch"': [sys.executable, "-c", "import torch"],
            "convitac --help": [*py, "--help"],
            "predict, torch, one sample": [*py, "predict", str(run), "--runtime", "torch",
                                           *forms["one sample"]],
        }  # fmt: skip
        for form, extra in forms.items():
            commands[f"predict, onnxruntime, {form}"] = [
                *py, "predict", str(run), "--runtime", "onnxruntime", *extra
            ]  # fmt: skip
        versions = {"": os.environ.get("PYTHONPATH", "")}
        if args.before:
            versions = {" (before)": str(Path(args.before).resolve()), **versions}
        times: dict[str, list[float]] = {}
        torch_loaded: dict[str, str] = {}
        for _ in range(args.repeats):
            for name, cmd in commands.items():
                for tag, path in versions.items():
                    if tag and "import torch" in name:  # the same command in either version
                        continue
                    env = {**os.environ, "PYTHONPATH": path} if tag else dict(os.environ)
                    t0 = time.perf_counter()
                    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
                    times.setdefault(name + tag, []).append(time.perf_counter() - t0)
                    if res.returncode != 0:
                        raise SystemExit(f"{name}{tag} failed: {res.stderr[-1500:]}")
                    if "BENCH-TORCH" in res.stderr:
                        torch_loaded[name + tag] = "yes"
                    elif "BENCH-NO-TORCH" in res.stderr:
                        torch_loaded[name + tag] = "no"
    ref = statistics.median(times["predict, torch, one sample"])
    size, n_v, n_t = (spec["input"][k] for k in ("image_size", "vision_frames", "touch_frames"))
    print(f"process start to first answer, {args.repeats} runs each, interleaved; model "
          f"{spec['name']} at {size} px, {n_v}+{n_t} frames")  # fmt: skip
    print("| command | wall s (median) | min-max | vs predict, torch | imports torch |")
    print("|---|---|---|---|---|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| {name} | {med:.3f} | {min(ts):.3f}-{max(ts):.3f} | {med / ref:.2f}x | "
              f"{torch_loaded.get(name, 'yes')} |")  # fmt: skip


if __name__ == "__main__":
    main()
