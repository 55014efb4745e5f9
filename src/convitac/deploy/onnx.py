"""ONNX export of any registered model (ConViTac with or without CEC, the baselines).

The graph takes ``vision (B, Nv, 3, S, S)`` and ``touch (B, Nt, 3, S, S)`` float32, already scaled
and normalised (:func:`convitac.data.transforms.prepare`), and returns ``logits (B, classes)``;
the batch axis is dynamic. A frozen contrastive encoder is part of the graph. Exported with
``torch.onnx.export(dynamo=True)`` (needs ``onnx`` and ``onnxscript``: ``pip install
convitac[onnx]``).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


class _Logits(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        return self.model(vision, touch)


def export_onnx(model: nn.Module, spec: dict[str, Any], path: str | Path) -> Path:
    """Write ``path`` (``model.onnx``) for ``model`` with the input shape from ``spec``."""
    from convitac.data.decode import optional_module

    optional_module("onnx", "onnx", "ONNX export")
    optional_module("onnxscript", "onnx", "ONNX export")
    kw = spec["kwargs"]
    size, nv, nt = int(kw["img_size"]), int(kw["vision_frames"]), int(kw["touch_frames"])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    v, t = torch.randn(2, nv, 3, size, size), torch.randn(2, nt, 3, size, size)
    batch = torch.export.Dim("batch", min=1, max=4096)
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Logits(model),
            (v, t),
            str(tmp),
            input_names=["vision", "touch"],
            output_names=["logits"],
            dynamic_shapes={"vision": {0: batch}, "touch": {0: batch}},
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    tmp.replace(path)
    return path


def onnx_parity(model: nn.Module, path: str | Path, batch: int = 3, seed: int = 0) -> float:
    """Max |logits_onnxruntime - logits_torch| on one random input batch."""
    from convitac.data.decode import optional_module

    ort = optional_module("onnxruntime", "onnx", "running ONNX models")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    shapes = {i.name: i.shape for i in session.get_inputs()}
    g = torch.Generator().manual_seed(seed)
    feeds = {n: torch.randn(batch, *s[1:], generator=g) for n, s in shapes.items()}
    ours = model.eval()(feeds["vision"], feeds["touch"]).detach().numpy()
    theirs = session.run(None, {n: x.numpy() for n, x in feeds.items()})[0]
    return float(np.abs(ours - theirs).max())
