"""``convitac bench``: parameters, latency and throughput, with and without CEC, fp32 and bf16.

All variants are built up front and measured interleaved in one process (variant after variant,
repeat after repeat), warm-up excluded, and the median of the repeats is reported with the spread
(min-max), because run-to-run noise on a shared machine is large. The paper's figures (RTX 3080Ti,
Table/Figure of the ConViTac paper) are printed beside ours, labelled as the paper's.
"""

from __future__ import annotations

import csv
import json
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from convitac.errors import UserError
from convitac.models import create_model, param_mib

# The paper's numbers: parameters (MiB) and FPS without / with CEC, on an RTX 3080Ti.
PAPER = {"none": {"params_mib": 168.07, "fps": 38.17}, "both": {"params_mib": 259.86, "fps": 31.85}}
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}
# The paper's figures describe this architecture at this size; other sizes are not comparable.
PAPER_MODEL, PAPER_IMAGE_SIZE = "convitac_small", 224


def _timed(
    model: torch.nn.Module, v: torch.Tensor, t: torch.Tensor, dtype: torch.dtype | None
) -> float:
    device = v.device
    with (
        torch.no_grad(),
        torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None),
    ):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        model(v, t)
        if device.type == "cuda":
            torch.cuda.synchronize()
    return time.perf_counter() - t0


def bench(
    model: str = "convitac_small",
    image_size: int = 224,
    frames: int = 2,
    batch_size: int = 8,
    repeats: int = 5,
    warmup: int = 1,
    precisions: Sequence[str] = ("fp32", "bf16"),
    conditionings: Sequence[str] = ("none", "both"),
    num_classes: int = 20,
    device: str = "cpu",
    cec_frames: int | None = None,
    cec_image_size: int | None = None,
) -> list[dict[str, Any]]:
    """Measure every (conditioning, precision); returns one row each. ``cec_frames`` and
    ``cec_image_size`` are CEC's inference setting (``model.cec_*``; None: every frame, full
    size), so the overhead printed is that of the setting a config trains and exports."""
    for p in precisions:
        if p not in PRECISIONS:
            raise UserError(f"precision must be one of {sorted(PRECISIONS)}, got {p!r}")
    dev = torch.device(device)
    torch.manual_seed(0)
    models = {
        c: create_model(
            model,
            num_classes=num_classes,
            img_size=image_size,
            vision_frames=frames,
            touch_frames=frames,
            conditioning=c,
            **({"cec_frames": cec_frames, "cec_image_size": cec_image_size} if c != "none" else {}),
        )
        .to(dev)
        .eval()
        for c in conditionings
    }
    inputs = {
        b: (
            torch.randn(b, frames, 3, image_size, image_size, device=dev),
            torch.randn(b, frames, 3, image_size, image_size, device=dev),
        )
        for b in sorted({1, batch_size})
    }
    cells = [(c, p) for c in conditionings for p in precisions]
    for c, p in cells:  # warm-up, excluded
        for v, t in inputs.values():
            for _ in range(warmup):
                _timed(models[c], v, t, PRECISIONS[p])
    latency: dict[tuple[str, str], list[float]] = {cell: [] for cell in cells}
    throughput: dict[tuple[str, str], list[float]] = {cell: [] for cell in cells}
    for _ in range(repeats):  # interleaved: every variant once per repeat
        for c, p in cells:
            latency[c, p].append(_timed(models[c], *inputs[1], PRECISIONS[p]))
            v, t = inputs[batch_size]
            throughput[c, p].append(batch_size / _timed(models[c], v, t, PRECISIONS[p]))
    rows = []
    for c, p in cells:
        m = models[c]
        trainable = param_mib(q for q in m.parameters() if q.requires_grad)
        lat, thr = latency[c, p], throughput[c, p]
        rows.append(
            {
                "model": model,
                "cec": c != "none",
                "precision": p,
                "image_size": image_size,
                "frames": frames,
                "cec_frames": cec_frames if c != "none" else None,
                "cec_image_size": cec_image_size if c != "none" else None,
                "params_mib": param_mib(m.parameters()),
                "trainable_mib": trainable,
                "frozen_mib": param_mib(m.parameters()) - trainable,
                "latency_ms_b1": 1000 * statistics.median(lat),
                "latency_ms_min": 1000 * min(lat),
                "latency_ms_max": 1000 * max(lat),
                "batch": batch_size,
                "samples_s": statistics.median(thr),
                "samples_s_min": min(thr),
                "samples_s_max": max(thr),
                "samples_s_repeats": list(thr),  # in repeat order: pairs with the other variant's
                "paper_params_mib": PAPER.get(c if c == "none" else "both", {}).get("params_mib"),
                "paper_fps": PAPER.get(c if c == "none" else "both", {}).get("fps"),
                "paper_comparable": model == PAPER_MODEL and image_size == PAPER_IMAGE_SIZE,
            }
        )
    return rows


def format_bench(rows: Sequence[dict[str, Any]]) -> str:
    """The table, then per precision what CEC changes, from ratios paired within each repeat.

    The paper's figures appear only for its architecture and size (``convitac_small``, 224 px);
    the throughput change is the median of per-repeat ratios (with / without CEC, measured back
    to back), with their range, beside the run-to-run spread of the same variant, so a change
    inside the noise reads as such.
    """
    comparable = all(r.get("paper_comparable", True) for r in rows)
    paper_cols = " paper: params MiB | paper: FPS (RTX 3080Ti) |" if comparable else ""
    lines = [
        "| CEC | precision | params MiB (trainable / frozen) | latency b=1 ms (min-max) | "
        "samples/s b=B (min-max) |" + paper_cols,
        "|---|---|---|---|---|" + ("---|---|" if comparable else ""),
    ]
    for r in rows:
        paper = f" {r['paper_params_mib']} | {r['paper_fps']} |" if comparable else ""
        lines.append(
            f"| {'with' if r['cec'] else 'without'} | {r['precision']} | {r['params_mib']:.2f} "
            f"({r['trainable_mib']:.2f} / {r['frozen_mib']:.2f}) | {r['latency_ms_b1']:.1f} "
            f"({r['latency_ms_min']:.1f}-{r['latency_ms_max']:.1f}) | {r['samples_s']:.2f} "
            f"({r['samples_s_min']:.2f}-{r['samples_s_max']:.2f}), B={r['batch']} |" + paper
        )
    by = {(r["cec"], r["precision"]): r for r in rows}
    for p in sorted({r["precision"] for r in rows}):
        if (False, p) not in by or (True, p) not in by:
            continue
        a, b = by[False, p], by[True, p]
        ratios = [
            y / x for x, y in zip(a["samples_s_repeats"], b["samples_s_repeats"], strict=True)
        ]
        change = [100 * (q - 1) for q in ratios]
        spread = 100 * (a["samples_s_max"] - a["samples_s_min"]) / a["samples_s"]
        text = (
            f"\n{p}: CEC adds {100 * (b['params_mib'] / a['params_mib'] - 1):+.1f}% parameters and "
            f"changes throughput by {statistics.median(change):+.1f}% (median of {len(change)} "
            f"paired repeats, range {min(change):+.1f}% to {max(change):+.1f}%; the same "
            f"variant's throughput varied by {spread:.0f}% across repeats)"
        )
        if comparable:
            text += (
                " (paper: 168.07 -> 259.86 MiB, +54.6%, its text's +35.4% being the increase as "
                "a share of the larger size; 38.17 -> 31.85 FPS, -16.6%, on an RTX 3080Ti)"
            )
        lines.append(text)
    if not comparable:
        lines.append(
            f"\n(The paper's figures, +54.6% parameters and -16.6% FPS with CEC on an RTX "
            f"3080Ti, describe {PAPER_MODEL} at {PAPER_IMAGE_SIZE} px; this model and size are "
            "not comparable with them.)"
        )
    return "\n".join(lines)


def write_bench(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".json":
        path.write_text(json.dumps(list(rows), indent=2))
    elif path.suffix == ".csv":
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    else:
        raise UserError(f"--out must end in .csv or .json, got {path}")
    return path
