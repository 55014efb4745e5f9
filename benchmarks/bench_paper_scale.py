"""Paper scale on this machine: ConViTac (convitac_small, 224 px, 2+2 frames) against a bare reference.

    python benchmarks/bench_paper_scale.py                      # the README's table (~15 min here)
    python benchmarks/bench_paper_scale.py --quick              # convitac_micro at 64 px: a smoke run
    python benchmarks/bench_paper_scale.py --profile            # where a bf16 training step goes
    python benchmarks/bench_paper_scale.py --profile --precision fp32   # the same without autocast
    python benchmarks/bench_paper_scale.py --sections compile   # run.compile against eager
    python benchmarks/bench_paper_scale.py --sections kernels   # attention and patch-embed kernels

One process; every variant of a (precision, batch) group is timed in turn, the group repeated
``--reps`` times (median and min-max reported), so a noisy neighbour slows every variant alike.

Variants:

* ``bare``: the same architecture with timm's defaults: timm's attention kernel (SDPA),
  ``torch.optim.AdamW()`` as constructed by default (foreach), ``E^c`` run on every step.
* ``ours``: what ``convitac train`` does: the attention kernel chosen per device, dtype and phase
  (``run.attention auto``), fused AdamW, ``E^c`` tokens computed once and cached (inputs not
  augmented; with Stage-2 augmentation on they cannot be, ``ours, E^c each step`` shows that case).
* inference rows add CEC's cheap settings: ``model.cec_frames 1`` (the last frame of each
  modality) and ``model.cec_image_size 112`` (``E^c`` on half-resolution frames).

FLOPs are counted once per variant with ``torch.utils.flop_counter`` (matmuls, convolutions and
attention, forward and backward); achieved TFLOP/s = counted FLOPs / median time. The matmul peak
is the best of square and model-shaped GEMMs in the same process. The loader rows read batches
from a memory-mapped 224 px cache with Stage-2 augmentation (brightness/contrast jitter) applied,
as a training step would see them. The streaming rows compare one prediction per new frame pair
with a token ring buffer against recomputing the window.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from convitac.data.loader import BatchLoader
from convitac.data.sample import ArrayDataset
from convitac.data.transforms import light_augment, normalize, to_unit
from convitac.engine.evaluate import precision_dtype
from convitac.engine.loop import build_optimizer
from convitac.models import create_model
from convitac.models.speed import attention_kernel, set_attention, set_patch_embed

NUM_CLASSES = 20
DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")  # --device overrides


def autocast(dtype: torch.dtype | None) -> Any:
    return torch.autocast(DEVICE.type, dtype=dtype or torch.float32, enabled=dtype is not None)


def sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def clock() -> float:
    sync()
    return time.perf_counter()


def build(name: str, size: int, conditioning: str, **kw: Any) -> torch.nn.Module:
    torch.manual_seed(0)
    return create_model(
        name,
        num_classes=NUM_CLASSES,
        img_size=size,
        vision_frames=2,
        touch_frames=2,
        conditioning=conditioning,
        conditioning_source="random_frozen" if conditioning != "none" else "stage1",
        **kw,
    ).to(DEVICE)


def timm_default_attention(model: torch.nn.Module) -> None:
    """timm's own choice (``use_fused_attn()``: SDPA where torch has it) and CEC's ``auto``."""
    from timm.layers import use_fused_attn

    for m in model.modules():
        if hasattr(m, "fused_attn"):
            m.fused_attn = use_fused_attn()
        elif hasattr(m, "attn_impl"):
            m.attn_impl = "auto"


def configure(
    model: torch.nn.Module, variant: str, dtype: torch.dtype | None, training: bool
) -> None:
    """The kernels of a variant, set on every call (variants of one group share a model)."""
    if variant == "bare":
        timm_default_attention(model)
        set_patch_embed(model, "conv")
    else:  # what `convitac train` / `Predictor` set on a CPU (run.attention auto)
        set_attention(
            model, attention_kernel("auto", DEVICE.type, dtype, training), include_cec=False
        )
        set_patch_embed(model, "matmul" if DEVICE.type == "cpu" else "conv")


# ---- one training step / one inference batch, per variant -------------------------------------
def inputs(batch: int, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised 2+2-frame vision and touch batches and labels on the benchmark's device."""
    g = torch.Generator().manual_seed(seed)
    v = normalize(torch.rand(batch, 2, 3, size, size, generator=g)).to(DEVICE)
    t = normalize(torch.rand(batch, 2, 3, size, size, generator=g)).to(DEVICE)
    y = torch.randint(NUM_CLASSES, (batch,), generator=g).to(DEVICE)
    return v, t, y


def train_step(
    model: torch.nn.Module, variant: str, dtype: torch.dtype | None, batch: int, size: int
) -> Callable[[], None]:
    v, t, y = inputs(batch, size, seed=1)
    trainable = [p for p in model.parameters() if p.requires_grad]
    if variant == "bare":
        opt: torch.optim.Optimizer = torch.optim.AdamW(trainable, lr=1e-4)
    else:
        opt = build_optimizer(trainable, "adamw", 1e-4, 0.05)
    tokens = None
    cec = getattr(model, "cec", None)
    if variant == "ours" and cec is not None:  # cached once per split in `convitac train`
        with torch.no_grad(), autocast(dtype):
            tokens = model.contrastive_tokens(v, t)

    def step() -> None:
        configure(model, variant, dtype, training=True)  # variants may share one model
        with autocast(dtype):
            loss = F.cross_entropy(model(v, t, tokens).float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def infer_step(
    model: torch.nn.Module, variant: str, dtype: torch.dtype | None, batch: int, size: int
) -> Callable[[], None]:
    v, t, _ = inputs(batch, size, seed=2)
    model.eval()

    @torch.no_grad()
    def step() -> None:
        configure(model, variant, dtype, training=False)
        with autocast(dtype):
            model(v, t)

    return step


def count_flops(fn: Callable[[], None]) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def matmul_peak(dtype: torch.dtype, shapes: list[tuple[int, int, int]], reps: int = 5) -> float:
    best = 0.0
    for m, k, n in shapes:
        a = torch.randn(m, k, dtype=dtype, device=DEVICE)
        b = torch.randn(k, n, dtype=dtype, device=DEVICE)
        for _ in range(3):
            a @ b
        t0 = clock()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * m * k * n * reps / (clock() - t0) / 1e12)
    return best


def measured_peaks(precisions: list[str], batch: int, size: int) -> dict[str, float]:
    """The matmul peak of each precision asked for: square GEMMs and the ViT-S MLP's shapes at
    ``batch`` samples of 2+2 frames (a bf16 peak on a CPU without bf16 units takes minutes)."""
    rows = batch * 4 * (size // 16) ** 2
    shapes = [(2048, 2048, 2048), (rows, 384, 1536), (rows, 1536, 384)]
    return {p: matmul_peak(precision_dtype(p) or torch.float32, shapes) for p in precisions}


def run_group(
    variants: dict[str, Callable[[], None]], reps: int, steps: int
) -> dict[str, list[float]]:
    for fn in variants.values():  # warm-up (allocator, oneDNN kernel selection)
        fn()
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(reps):
        for name, fn in variants.items():
            t0 = clock()
            for _ in range(steps):
                fn()
            times[name].append((clock() - t0) / steps)
    return times


def fmt_row(cells: list[Any]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


# ---- sections -------------------------------------------------------------------------------------
def speed_tables(args: argparse.Namespace, name: str, size: int) -> None:
    peaks = measured_peaks(args.precision, args.batch[-1], size)
    said = ", ".join(f"{p} {peaks[p]:.2f} TFLOP/s" for p in args.precision)
    print(f"matmul peak (same process): {said}\n")
    head = ["phase", "precision", "batch", "variant", "CEC", "samples/s (median)", "min-max",
            "GFLOP/sample", "TFLOP/s", "% of peak", "vs bare"]  # fmt: skip
    print(fmt_row(head))
    print(fmt_row(["---"] * len(head)))
    for prec in args.precision:
        dtype = precision_dtype(prec)
        for batch in args.batch:
            for phase in ("train", "infer"):
                models = {"none": build(name, size, "none"), "both": build(name, size, "both")}
                specs: dict[str, tuple[str, str, Callable[[], None]]] = {}
                make = train_step if phase == "train" else infer_step
                for cond in ("none", "both"):
                    for variant in ("bare", "ours"):
                        specs[f"{variant}/{cond}"] = (
                            variant, cond, make(models[cond], variant, dtype, batch, size)
                        )  # fmt: skip
                if phase == "train":
                    specs["ours, E^c each step/both"] = (
                        "ours, E^c each step",
                        "both",
                        train_step(models["both"], "ours-uncached", dtype, batch, size),
                    )
                else:
                    for label, kw in (
                        ("ours, cec_frames 1", {"cec_frames": 1}),
                        (f"ours, cec_image_size {size // 2}", {"cec_image_size": size // 2}),
                        (f"ours, cec_frames 1 + {size // 2} px",
                         {"cec_frames": 1, "cec_image_size": size // 2}),
                    ):  # fmt: skip
                        m = build(name, size, "both", **kw)
                        specs[f"{label}/both"] = (
                            label,
                            "both",
                            infer_step(m, "ours", dtype, batch, size),
                        )
                steps = {k: fn for k, (_, _, fn) in specs.items()}
                flops = {k: count_flops(fn) for k, fn in steps.items()}
                times = run_group(steps, args.reps, args.steps * (1 if phase == "train" else 3))
                ref = {c: statistics.median(times[f"bare/{c}"]) for c in ("none", "both")}
                for key, (variant, cond, _) in specs.items():
                    med = statistics.median(times[key])
                    tf = flops[key] / med / 1e12
                    peak = peaks[prec]
                    print(
                        fmt_row(
                            [
                                phase,
                                prec,
                                batch,
                                variant,
                                "yes" if cond == "both" else "no",
                                f"{batch / med:.2f}",
                                f"{batch / max(times[key]):.2f}-{batch / min(times[key]):.2f}",
                                f"{flops[key] / batch / 1e9:.1f}",
                                f"{tf:.3f}",
                                f"{100 * tf / peak:.0f}%",
                                f"{ref[cond] / med:.2f}x",
                            ]
                        )  # fmt: skip
                    )
                ours_none = statistics.median(times["ours/none"])
                for key in specs:
                    if key.endswith("/both") and key.startswith("ours"):
                        over = statistics.median(times[key]) / ours_none - 1
                        print(
                            f"<!-- {phase} {prec} b{batch}: CEC overhead of {key}: {100 * over:.0f}% -->"
                        )
                del models
    print()


def loader_table(args: argparse.Namespace, size: int, step_rate: float | None) -> None:
    n = 96
    with tempfile.TemporaryDirectory() as d:
        rng = np.random.default_rng(0)
        arrays = {}
        for mod in ("vision", "touch"):
            a = np.lib.format.open_memmap(
                Path(d) / f"{mod}.npy", mode="w+", dtype=np.uint8, shape=(n, 2, 3, size, size)
            )
            for i in range(n):
                a[i] = rng.integers(0, 256, (2, 3, size, size), dtype=np.uint8)
            a.flush()
            arrays[mod] = np.load(Path(d) / f"{mod}.npy", mmap_mode="r")
        labels = {"material": np.zeros(n, np.int64)}
        ds = ArrayDataset(vision=arrays["vision"], touch=arrays["touch"], labels=labels)
        print(
            fmt_row(
                ["data.num_workers", "batch", "loader + augmentation samples/s", "vs training step"]
            )
        )
        print(fmt_row(["---"] * 4))
        for workers in (0, 2):
            loader = BatchLoader(
                ds, args.batch[0], shuffle=True, drop_last=True, num_workers=workers
            )
            rates = []
            for epoch in range(3):
                loader.set_epoch(epoch)
                t0, seen = clock(), 0
                for b in loader:
                    for mod in ("vision", "touch"):
                        light_augment(to_unit(b[mod].to(DEVICE, non_blocking=True)))
                    seen += b["vision"].shape[0]
                rates.append(seen / (clock() - t0))
            rate = statistics.median(rates)
            ratio = f"{rate / step_rate:.0f}x" if step_rate else "n/a"
            print(fmt_row([workers, args.batch[0], f"{rate:.0f}", ratio]))
    print()


def stream_table(args: argparse.Namespace, name: str, size: int) -> None:
    from convitac.deploy.predict import Predictor
    from convitac.engine.train import input_spec

    print(fmt_row(["N frames", "windowed ms/prediction", "ring buffer ms/prediction", "speed-up"]))
    print(fmt_row(["---"] * 4))
    for n in args.stream_frames:
        torch.manual_seed(0)
        kw = dict(num_classes=NUM_CLASSES, img_size=size, vision_frames=n, touch_frames=n,
                  conditioning="both", conditioning_source="random_frozen")  # fmt: skip
        model = create_model(name, **kw)
        spec = {"kwargs": kw, "input": input_spec(kw), "num_classes": NUM_CLASSES}
        pred = Predictor(model, spec, device=str(DEVICE))
        frames = np.random.default_rng(0).integers(0, 256, (n + 6, 2, 3, size, size), np.uint8)
        res = {}
        for cache in (False, True):
            s = pred.stream(cache=cache)
            for i in range(n - 1):  # fill the window
                s.push(frames[i, 0], frames[i, 1])
            ts = []
            for i in range(n - 1, n + 5):
                t0 = clock()
                s.push(frames[i, 0], frames[i, 1])
                ts.append(clock() - t0)
            res[cache] = statistics.median(ts[1:])
        print(
            fmt_row(
                [
                    n,
                    f"{res[False] * 1e3:.0f}",
                    f"{res[True] * 1e3:.0f}",
                    f"{res[False] / res[True]:.1f}x",
                ]
            )
        )
    print()


# Self-time categories of a profiled step; the first pattern an op's name contains decides.
# "matrix" is the work the FLOP counter counts (GEMMs, convolutions, fused attention kernels).
CATEGORIES: list[tuple[str, tuple[str, ...]]] = [
    ("matrix: mm, addmm, bmm, conv, fused attention",
     ("::mm", "::addmm", "::bmm", "::baddbmm", "convolution", "scaled_dot_product", "flash_attention")),
    ("dtype casts (copy_, to)", ("::copy_", "::_to_copy", "::to")),
    ("GELU forward + backward", ("gelu",)),
    ("softmax forward + backward", ("softmax",)),
    ("LayerNorm forward + backward", ("layer_norm",)),
    ("optimizer (AdamW, every op under Optimizer.step)", ("adam", "_foreach_")),
    ("sums, adds, muls, concatenations, layout", ("::sum", "::add", "::mul", "::div", "::cat", "::clone",
                                                  "::contiguous", "::fill_", "::zero_", "::transpose",
                                                  "::permute", "::reshape", "::view", "::empty")),
]  # fmt: skip
MATRIX, OPTIMIZER = CATEGORIES[0][0], CATEGORIES[5][0]


def categorise(key: str) -> str:
    if key.startswith("Optimizer."):  # the optimizer's own record_function ranges
        return OPTIMIZER
    for label, patterns in CATEGORIES:
        if any(p in key for p in patterns):
            return label
    return "other"


def profiled_step(
    step: Callable[[], None],
) -> tuple[float, dict[str, float], list[tuple[str, float]]]:
    """One profiled call of ``step`` (after a warm-up): wall seconds, self seconds per category
    (an op called from ``Optimizer.step`` counts as the optimizer's, whatever its name), and the
    self seconds of each op name."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    step()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if DEVICE.type == "cuda" else [])
    t0 = clock()
    with torch_profile(activities=acts) as prof:
        step()
        sync()
    wall = clock() - t0
    cats: dict[str, float] = {}
    per_op: dict[str, float] = {}
    for e in prof.events():
        sec = e.self_cpu_time_total / 1e6
        parent, cat = e, None
        while parent is not None and cat is None:
            if parent.name.startswith("Optimizer.step"):
                cat = OPTIMIZER
            parent = parent.cpu_parent
        cat = cat or categorise(e.name)
        cats[cat] = cats.get(cat, 0.0) + sec
        per_op[e.name] = per_op.get(e.name, 0.0) + sec
    return wall, cats, sorted(per_op.items(), key=lambda r: -r[1])


def profile(args: argparse.Namespace, name: str, size: int) -> None:
    """Where a training step goes (``--precision``'s first, ``--batch``'s first), ours against
    bare, without and with CEC, and what that bounds: with every op but the matrix products at
    zero time, and with the matrix products at the measured matmul peak as well, how far ours
    could get ahead of bare's step."""
    prec, batch = args.precision[0], args.batch[0]
    dtype = precision_dtype(prec)
    peak = measured_peaks([prec], batch, size)[prec]
    print(f"matmul peak (same process): {prec} {peak:.3f} TFLOP/s\n")
    for cond in ("none", "both"):
        model = build(name, size, cond)
        steps = {v: train_step(model, v, dtype, batch, size) for v in ("bare", "ours")}
        flops = {v: count_flops(fn) for v, fn in steps.items()}
        times = {v: statistics.median(ts) for v, ts in run_group(steps, args.reps, args.steps).items()}  # fmt: skip
        prof = {v: profiled_step(fn)[1:] for v, fn in steps.items()}
        cec = "CEC" if cond == "both" else "no CEC"
        print(f"training step, {prec}, batch {batch}, {cec}: self time per category, one profiled step each\n")  # fmt: skip
        print(fmt_row(["category", "bare ms", "bare share", "ours ms", "ours share"]))
        print(fmt_row(["---"] * 5))
        for label in [c for c, _ in CATEGORIES] + ["other"]:
            cells = [label]
            for variant in ("bare", "ours"):
                cats = prof[variant][0]
                sec = cats.get(label, 0.0)
                cells += [f"{sec * 1e3:.0f}", f"{100 * sec / sum(cats.values()):.1f}%"]
            print(fmt_row(cells))
        ocats, oops = prof["ours"]
        share = ocats.get(MATRIX, 0.0) / sum(ocats.values())  # of ours' profiled self time
        tf = {v: flops[v] / 1e12 / times[v] for v in steps}
        print(
            f"\nUnprofiled, median of {args.reps}: bare {times['bare']:.2f} s a step "
            f"({flops['bare'] / batch / 1e9:.1f} GFLOP/sample, {100 * tf['bare'] / peak:.0f}% of peak), "
            f"ours {times['ours']:.2f} s ({flops['ours'] / batch / 1e9:.1f} GFLOP/sample, "
            f"{100 * tf['ours'] / peak:.0f}% of peak): ours / bare {times['bare'] / times['ours']:.2f}x. "
            f"Ours' matrix products ({100 * share:.0f}% of its profiled self time) run at "
            f"{100 * tf['ours'] / share / peak:.0f}% of peak.\n"
            f"Bounds on ours / bare, {cec}: every op but the matrix products at zero time "
            f"<= {times['bare'] / (times['ours'] * share):.2f}x; the matrix products at the "
            f"measured peak as well <= {times['bare'] * peak * 1e12 / flops['ours']:.2f}x.\n"
        )
        print(fmt_row(["op of ours (self time)", "category", "ms", "share"]))
        print(fmt_row(["---"] * 4))
        total = sum(sec for _, sec in oops)
        for key, sec in oops[:12]:
            print(fmt_row([key, categorise(key), f"{sec * 1e3:.0f}", f"{100 * sec / total:.1f}%"]))
        print()
        del model


def kernel_table(args: argparse.Namespace, name: str, size: int) -> None:
    """One ViT of the model (timm, as ConViTac builds it) on a batch of frames: each kernel choice
    against the other, fwd+bwd (training) and fwd (inference), at ``--precision``'s first; time
    ratio > 1: the first choice is slower."""
    from convitac.models.encoders import FrameEncoder

    big = name == "convitac_small"
    torch.manual_seed(0)
    enc = FrameEncoder(size, 16, 384 if big else 64, 12 if big else 2, 6 if big else 4).to(DEVICE)
    x = torch.randn(args.batch[-1], 1, 3, size, size, device=DEVICE)
    dtype = precision_dtype(args.precision[0])

    def run(attn: str, patch: str, train: bool) -> Callable[[], None]:
        def step() -> None:
            set_attention(enc, attn)
            set_patch_embed(enc, patch)
            with autocast(dtype), torch.set_grad_enabled(train):
                y = enc(x)
            if train:
                y.float().sum().backward()

        return step

    print(f"one ViT of the model, {args.precision[0]}\n")
    print(fmt_row(["frames", "phase", "choice", "A ms", "B ms", "A / B"]))
    print(fmt_row(["---"] * 6))
    for train in (True, False):
        pairs = {
            "attention: SDPA (A) vs explicit (B)": (run("sdpa", "conv", train), run("math", "conv", train)),
            "patch embedding: conv (A) vs matmul (B)": (run("math", "conv", train), run("math", "matmul", train)),
        }  # fmt: skip
        for label, (a, b) in pairs.items():
            times = run_group({"A": a, "B": b}, args.reps, args.steps)
            ta, tb = statistics.median(times["A"]), statistics.median(times["B"])
            phase = "train" if train else "infer"
            print(
                fmt_row(
                    [
                        x.shape[0],
                        phase,
                        label,
                        f"{ta * 1e3:.0f}",
                        f"{tb * 1e3:.0f}",
                        f"{ta / tb:.2f}",
                    ]
                )
            )
    print()


def cec_table(args: argparse.Namespace, name: str, size: int) -> None:
    """CEC's inference overhead per setting: each repetition times every setting in turn and the
    overhead is the median over repetitions of (time with the setting / time without CEC) - 1,
    a paired ratio that a machine slowing down between repetitions does not bias."""
    batch = args.batch[0]
    half, quarter = size // 2, max(16, round(size / 64) * 16)  # multiples of the 16 px patch
    settings = {
        "no CEC": build(name, size, "none"),
        "CEC, every frame at full size (default)": build(name, size, "both"),
        "cec_frames 1": build(name, size, "both", cec_frames=1),
        f"cec_image_size {half}": build(name, size, "both", cec_image_size=half),
        f"cec_frames 1, cec_image_size {half}": build(name, size, "both", cec_frames=1, cec_image_size=half),
        f"cec_frames 1, cec_image_size {quarter}": build(name, size, "both", cec_frames=1, cec_image_size=quarter),
        f"conditioning touch, cec_frames 1, cec_image_size {half}": build(
            name, size, "touch", cec_frames=1, cec_image_size=half
        ),
        f"conditioning touch, cec_frames 1, cec_image_size {quarter}": build(
            name, size, "touch", cec_frames=1, cec_image_size=quarter
        ),
    }  # fmt: skip
    prec = args.precision[0]
    steps = {
        k: infer_step(m, "ours", precision_dtype(prec), batch, size) for k, m in settings.items()
    }
    flops = {k: count_flops(fn) for k, fn in steps.items()}
    times = run_group(steps, args.cec_reps, 3)
    base = times["no CEC"]
    print(
        fmt_row(
            [
                f"inference, {prec}, batch {batch}",
                "samples/s",
                "GFLOP/sample",
                "CEC overhead (paired median)",
                "FLOP overhead",
            ]
        )
    )
    print(fmt_row(["---"] * 5))
    for k in settings:
        ratios = [a / b for a, b in zip(times[k], base, strict=True)]
        over = statistics.median(ratios) - 1
        fover = flops[k] / flops["no CEC"] - 1
        print(fmt_row([k, f"{batch / statistics.median(times[k]):.2f}", f"{flops[k] / batch / 1e9:.1f}",
                       f"{100 * over:+.0f}%", f"{100 * fover:+.0f}%"]))  # fmt: skip
    print()


def compile_table(args: argparse.Namespace, name: str, size: int) -> None:
    """``run.compile``: torch.compile'd training step against eager, no CEC, at ``--precision``'s
    first."""
    from convitac.models.speed import maybe_compile

    batch = args.batch[0]
    eager_model = build(name, size, "none")
    compiled_model = maybe_compile(build(name, size, "none"), True)
    prec = args.precision[0]
    eager = train_step(eager_model, "ours", precision_dtype(prec), batch, size)
    compiled = train_step(compiled_model, "ours", precision_dtype(prec), batch, size)
    t0 = clock()
    compiled()  # compiles forward and backward
    compile_s = clock() - t0
    times = run_group({"eager": eager, "compiled": compiled}, args.reps, args.steps)
    e, c = statistics.median(times["eager"]), statistics.median(times["compiled"])
    print(
        fmt_row(
            [
                f"training step, {prec}, batch",
                "eager samples/s",
                "compiled samples/s",
                "ratio",
                "first compiled step s",
            ]
        )
    )
    print(fmt_row(["---"] * 5))
    print(
        fmt_row(
            [batch, f"{batch / e:.2f}", f"{batch / c:.2f}", f"{e / c:.2f}x", f"{compile_s:.0f}"]
        )
    )
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="convitac_micro at 64 px")
    ap.add_argument("--batch", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--precision", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1)
    ap.add_argument("--stream-frames", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--sections", nargs="+", default=["speed", "cec", "loader", "stream"],
                    choices=["speed", "kernels", "cec", "loader", "stream", "profile", "compile"])  # fmt: skip
    ap.add_argument("--cec-reps", type=int, default=7)
    ap.add_argument(
        "--profile",
        action="store_true",
        help="only the training-step profile (--precision and --batch: their first)",
    )
    ap.add_argument("--step-rate", type=float, default=None,
                    help="training samples/s to compare the loader with (default: measured)")  # fmt: skip
    ap.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    args = ap.parse_args()
    global DEVICE
    if args.device:
        DEVICE = torch.device(args.device)
    name, size = ("convitac_micro", 64) if args.quick else ("convitac_small", 224)
    where = (
        torch.cuda.get_device_name()
        if DEVICE.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    print(f"# {name} at {size} px, 2+2 frames, torch {torch.__version__}, {where}\n")
    if args.profile:
        profile(args, name, size)
        return
    if "speed" in args.sections:
        speed_tables(args, name, size)
    if "kernels" in args.sections:
        kernel_table(args, name, size)
    if "cec" in args.sections:
        cec_table(args, name, size)
    if "loader" in args.sections:
        rate = args.step_rate
        if rate is None:
            model = build(name, size, "none")
            prec = args.precision[0]
            step = train_step(model, "ours", precision_dtype(prec), args.batch[0], size)
            step()
            t0 = clock()
            step()
            rate = args.batch[0] / (clock() - t0)
            print(
                f"training step (ours, {prec}, no CEC, batch {args.batch[0]}): {rate:.2f} samples/s\n"
            )
        loader_table(args, size, rate)
    if "stream" in args.sections:
        stream_table(args, name, size)
    if "compile" in args.sections:
        compile_table(args, name, size)
    if "profile" in args.sections:
        profile(args, name, size)


if __name__ == "__main__":
    main()
