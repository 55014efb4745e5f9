"""The two pictures every run directory gets: training curves and the test confusion matrix."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(metrics_file: str | Path, out: str | Path) -> Path | None:
    """``curves.png``: per-epoch training loss (left), every accuracy / F1 logged (middle) and,
    where logged, modality use (right): the share of CEC's attention on the touch keys and the
    touch / vision encoder gradient-norm ratio.

    Reads the epoch rows of ``metrics.jsonl`` (those with ``train_loss``); ``None`` when there are
    none yet.
    """
    rows = [json.loads(x) for x in Path(metrics_file).read_text().splitlines() if x.strip()]
    epochs = [r for r in rows if "train_loss" in r]
    if not epochs:
        return None
    plt = _pyplot()
    x = [r["epoch"] + 1 for r in epochs]
    scores = sorted({k for r in epochs for k in r if k.endswith(("acc", "accuracy", "f1"))})
    use = [k for k in ("attention_touch", "grad_ratio_touch_vision") if any(k in r for r in epochs)]
    n = 1 + bool(scores) + bool(use)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.2))
    axes = list(axes) if n > 1 else [axes]
    axes[0].plot(x, [r["train_loss"] for r in epochs], marker="o", ms=3)
    axes[0].set(xlabel="epoch", ylabel="training loss", title=f"{epochs[0]['stage']}: loss")
    if scores:
        for k in scores:
            pts = [(r["epoch"] + 1, r[k]) for r in epochs if k in r]
            axes[1].plot(*zip(*pts, strict=True), marker="o", ms=3, label=k)
        axes[1].set(xlabel="epoch", ylabel="score", ylim=(0, 1.02), title="accuracy / F1")
        axes[1].legend(fontsize=7)
    if use:
        ax = axes[-1]
        labels = {
            "attention_touch": "CEC attention on touch keys (val)",
            "grad_ratio_touch_vision": "grad norm touch / vision (train)",
        }
        for k in use:
            pts = [(r["epoch"] + 1, r[k]) for r in epochs if k in r]
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=labels[k])
        ax.axhline(1.0 if "grad_ratio_touch_vision" in use else 0.5, color="k", lw=0.6, ls=":")
        ax.set(xlabel="epoch", title="modality use")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_confusion(
    confusion: Sequence[Sequence[int]], names: Sequence[str], out: str | Path, title: str = ""
) -> Path:
    """``confusion.png``: counts with true classes as rows and predicted classes as columns."""
    import numpy as np

    plt = _pyplot()
    m = np.asarray(confusion)
    k = len(m)
    size = max(3.5, 0.45 * k + 2)
    fig, ax = plt.subplots(figsize=(size, size))
    ax.imshow(m, cmap="Blues")
    ax.set_xticks(range(k), list(names), rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(k), list(names), fontsize=7)
    ax.set(xlabel="predicted class", ylabel="true class", title=title)
    top = m.max() if m.size else 0
    for i in range(k):
        for j in range(k):
            ax.text(
                j,
                i,
                int(m[i, j]),
                ha="center",
                va="center",
                fontsize=6,
                color="white" if m[i, j] > top / 2 else "black",
            )
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
