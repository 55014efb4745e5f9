"""A confusion matrix as text, without torch (``predict --runtime onnxruntime`` prints it too);
:mod:`convitac.engine.evaluate` re-exports it beside the torch metrics."""

from __future__ import annotations


def format_confusion(confusion: list[list[int]], names: list[str] | None = None) -> str:
    k = len(confusion)
    names = names or [str(i) for i in range(k)]
    width = max(5, *(len(x) for x in names))
    head = " " * width + " | " + " ".join(f"{x:>{width}}" for x in names)
    rows = [head, "-" * len(head)]
    for name, row in zip(names, confusion, strict=True):
        rows.append(f"{name:>{width}} | " + " ".join(f"{int(c):>{width}}" for c in row))
    return "\n".join(rows)
