"""Evaluation: accuracy, macro-F1, confusion matrix, majority-class chance, speed.

The metrics come from the confusion matrix, in plain torch: torchmetrics' definitions (a test holds
them equal) without the dependency. Lightning Fabric imports torchmetrics whenever it is installed,
and that import added about 1.7 s to every command's start-up on 2 CPU cores.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from convitac.data.loader import BatchLoader
from convitac.data.preprocess import model_inputs
from convitac.engine.confusion import format_confusion  # noqa: F401  (re-exported)


def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Counts, rows = truth, columns = prediction (int64, ``num_classes`` x ``num_classes``)."""
    if len(target) and (int(target.min()) < 0 or int(target.max()) >= num_classes):
        raise ValueError(
            f"labels must lie in [0, {num_classes}), got {target.min()}..{target.max()}"
        )
    flat = target.long() * num_classes + pred.long()
    return torch.bincount(flat, minlength=num_classes**2).reshape(num_classes, num_classes)


def accuracy_and_macro_f1(confusion: torch.Tensor) -> tuple[float, float]:
    """Accuracy and macro-F1 from a confusion matrix. A class's F1 is 2tp / (2tp + fp + fn); the
    macro mean leaves out classes that are neither in the truth nor predicted (as torchmetrics'
    ``average="macro"`` does), and an empty matrix scores 0."""
    cm = confusion.double()
    tp = cm.diagonal()
    fp, fn = cm.sum(0) - tp, cm.sum(1) - tp
    total = cm.sum()
    acc = float(tp.sum() / total) if total > 0 else 0.0
    seen = (tp + fp + fn) > 0
    if not bool(seen.any()):
        return acc, 0.0
    f1 = 2 * tp[seen] / (2 * tp[seen] + fp[seen] + fn[seen])
    return acc, float(f1.mean())


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    dataset: Any,
    task: str,
    num_classes: int,
    device: torch.device | str = "cpu",
    batch_size: int = 64,
    tokens: torch.Tensor | None = None,
    autocast_dtype: torch.dtype | None = None,
) -> dict[str, Any]:
    """Score ``model`` on every sample of ``dataset`` once.

    Args:
        tokens: optional cached contrastive tokens, indexed like ``dataset``.
        autocast_dtype: e.g. ``torch.bfloat16`` to evaluate under autocast.

    Returns:
        ``accuracy``, ``macro_f1``, ``confusion`` (list of lists, rows = truth), ``chance``
        (majority-class accuracy on this set), ``n`` and ``samples_per_s`` (model time only).
    """
    device = torch.device(device)
    was_training = model.training
    model.eval()
    # Every caller scores the whole split itself, so no cross-process sync (rank 0 may be alone).
    cm = torch.zeros(num_classes, num_classes, dtype=torch.long)
    model_time, n = 0.0, 0
    for batch in BatchLoader(dataset, batch_size):
        y = batch["labels"][task]
        v = model_inputs(model, batch["vision"].to(device), "vision")
        t = model_inputs(model, batch["touch"].to(device), "touch")
        tok = tokens[batch["index"]].to(device) if tokens is not None else None
        t0 = time.perf_counter()
        with torch.autocast(
            device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None
        ):
            logits = model(v, t, tok) if tok is not None else model(v, t)
        pred = logits.float().argmax(1).cpu()
        model_time += time.perf_counter() - t0
        n += len(y)
        cm += confusion_matrix(pred, y, num_classes)
    model.train(was_training)
    acc, f1 = accuracy_and_macro_f1(cm)
    per_class = cm.sum(1)  # the truth's class counts
    return {
        "accuracy": acc,
        "macro_f1": f1,
        "confusion": cm.tolist(),
        "chance": int(per_class.max()) / int(per_class.sum()),
        "n": int(n),
        "samples_per_s": n / max(model_time, 1e-9),
    }


@torch.no_grad()
def cache_tokens(
    model: Any,
    ds: Any,
    device: torch.device | str,
    autocast_dtype: torch.dtype | None,
    batch_size: int = 64,
) -> torch.Tensor:
    """Frozen ``E^c`` tokens for every sample of ``ds``: (M, Lq, Dc) on the CPU.

    Computed under the run's autocast and stored in the dtype autocast computes in (fp32 without
    it), so cached and uncached evaluation see tokens of the same precision.
    """
    device = torch.device(device)
    chunks = []
    store = autocast_dtype or torch.float32
    for batch in BatchLoader(ds, batch_size):
        v, t = (
            model_inputs(model, batch["vision"].to(device), "vision"),
            model_inputs(model, batch["touch"].to(device), "touch"),
        )
        with torch.autocast(
            device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None
        ):
            chunks.append(model.contrastive_tokens(v, t).to(store).cpu())
    return torch.cat(chunks)


def score(
    model: Any,
    dataset: Any,
    task: str,
    num_classes: int,
    device: torch.device | str = "cpu",
    autocast_dtype: torch.dtype | None = None,
) -> dict[str, Any]:
    """Score a split the one way every reported number is computed (train's final test, eval).

    With a cacheable CEC the frozen tokens are computed first (:func:`cache_tokens`), exactly as
    for validation during training; then :func:`evaluate` runs the rest of the model.
    """
    cec = getattr(model, "cec", None)
    tokens = None
    if cec is not None and cec.cacheable:
        tokens = cache_tokens(model, dataset, device, autocast_dtype)
    return evaluate(model, dataset, task, num_classes, device, 64, tokens, autocast_dtype)


def precision_dtype(precision: str | None) -> torch.dtype | None:
    """Autocast dtype of a Fabric precision string (``bf16-mixed`` -> bfloat16)."""
    p = str(precision or "")
    return torch.bfloat16 if p.startswith("bf16") else torch.float16 if p.startswith("16") else None


def collapse_warning(
    confusion: Any, names: list[str] | None, split: str, lr: float | None = None
) -> str | None:
    """A warning when every prediction on ``split`` is one class while the samples hold several:
    a collapsed model, whatever its accuracy (it scores the majority share at best). ``lr``, the
    run's learning rate where known, goes into the likely cause."""
    c = torch.as_tensor(confusion)
    if c.ndim != 2 or int(c.sum()) < 2:
        return None
    predicted = c.sum(0)
    present = int((c.sum(1) > 0).sum())
    if present < 2 or int((predicted > 0).sum()) != 1:
        return None
    k = int(predicted.argmax())
    name = names[k] if names and k < len(names) else str(k)
    rate = f" (train.lr {lr:g})" if lr is not None else ""
    return (
        f"warning: the model predicts {name!r} for every {split} sample ({int(c.sum())} of "
        f"{int(c.sum())}, {present} classes present): it collapsed to one class, and its accuracy "
        f"is that class's share. The likely cause is the learning rate{rate}: lower it (or check "
        "that the labels vary within the training split)"
    )


def eval_report(
    task: str,
    split: str,
    checkpoint: str | Path,
    class_names: list[str] | None,
    metrics: dict[str, Any],
    **extra: Any,
) -> dict[str, Any]:
    """``eval.json``'s content: what was scored (task, split, checkpoint, classes) and the metrics."""
    return {
        "task": task,
        "split": split,
        "checkpoint": str(checkpoint),
        "class_names": list(class_names) if class_names else None,
        **extra,
        **metrics,
    }


def write_eval(out_dir: str | Path, report: dict[str, Any], title: str = "") -> Path:
    """``eval.json`` and ``confusion.png`` (true rows, predicted columns, class names) in a run."""
    from convitac.viz.run_plots import plot_confusion

    out_dir = Path(out_dir)
    path = out_dir / "eval.json"
    path.write_text(json.dumps(report, indent=2))
    names = report.get("class_names") or [str(i) for i in range(len(report["confusion"]))]
    plot_confusion(report["confusion"], names, out_dir / "confusion.png", title)
    return path
