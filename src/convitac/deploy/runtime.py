"""Inference without torch: ONNX Runtime on an export's ``model.onnx``, numpy preprocessing.

``convitac predict --runtime onnxruntime`` (and ``auto`` where the export holds ``model.onnx``)
runs through :class:`OnnxPredictor`, which imports neither torch nor the model code: a process
answers in well under a second (``benchmarks/bench_startup.py``). Its inputs are converted as
training converts them (:func:`convitac.data.decode.image_to_frame`), then scaled, background
subtracted and normalised in numpy exactly as :mod:`convitac.data.preprocess` does in torch (the
statistics and the background mode from the export's ``config.json``, a background image from
its ``model.safetensors``). :class:`~convitac.deploy.predict.Predictor` is the torch form, with
the same methods.
"""

from __future__ import annotations

import collections
import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from convitac.data.decode import image_to_frame, optional_module, read_image
from convitac.errors import UserError

MEAN = (0.485, 0.456, 0.406)  # ImageNet statistics (convitac.data.transforms, without torch)
STD = (0.229, 0.224, 0.225)


@dataclass
class Prediction:
    """One prediction: the class, its probability and the top-k, plus where the input came from."""

    label: int
    name: str
    probability: float
    top: list[tuple[str, float]]
    source: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.source,
            "predicted": self.label,
            "class": self.name,
            "probability": self.probability,
            "top": [{"class": n, "probability": p} for n, p in self.top],
        }


def as_frames(frames: Any, size: int, count: int, what: str) -> np.ndarray:
    """(N, H, W, C) or (N, C, H, W) uint8 arrays/tensors, or a list of PIL images or paths ->
    (count, 3, size, size) uint8, through the training conversion."""
    if isinstance(frames, (list, tuple)) and frames and isinstance(frames[0], (str, Path)):
        out = [read_image(Path(f), size, f"{what}: ") for f in frames]
    elif isinstance(frames, (list, tuple)) and frames and isinstance(frames[0], Image.Image):
        out = [image_to_frame(im, size) for im in frames]
    else:
        arr = (  # a torch tensor, without importing torch
            frames.detach().cpu().numpy() if hasattr(frames, "detach") else np.asarray(frames)
        )
        if arr.ndim == 3:  # one frame
            arr = arr[None]
        if arr.ndim != 4:
            raise UserError(
                f"{what}: expected frames (N, H, W, 3) or (N, 3, H, W), got shape {arr.shape}"
            )
        if arr.dtype != np.uint8:
            raise UserError(f"{what}: expected uint8 frames (0-255), got {arr.dtype}")
        if arr.shape[1] in (1, 3, 4) and arr.shape[-1] not in (1, 3, 4):
            arr = arr.transpose(0, 2, 3, 1)  # channels first -> last
        out = []
        for f in arr:
            im = Image.fromarray(f[..., 0] if f.shape[-1] == 1 else f)
            out.append(image_to_frame(im, size))
    if len(out) != count:
        raise UserError(f"{what}: the model takes {count} frames per sample, got {len(out)}")
    return np.stack(out)


def unshare_gemm_weights(model: Any) -> list[str]:
    """Give every Gemm its own copy of a constant weight that another Gemm also reads; returns
    the nodes rewired. CEC's frozen encoder embeds the patches of both modalities with one weight,
    which the exporter may write as two Gemms on one reshaped weight; ONNX Runtime's dynamic
    quantiser then writes one transposed copy per node under the same name and the graph fails to
    load. With a copy each (a small weight, twice), each Gemm quantises on its own."""
    from onnx import numpy_helper

    graph = model.graph
    const = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:  # a Reshape of a constant is a constant (what the exporter writes)
        if node.op_type == "Reshape" and all(x in const for x in node.input[:2]):
            const[node.output[0]] = const[node.input[0]].reshape(const[node.input[1]])
    readers: dict[str, list[Any]] = {}
    for node in graph.node:
        if node.op_type == "Gemm" and len(node.input) > 1 and node.input[1] in const:
            readers.setdefault(node.input[1], []).append(node)
    rewired = []
    for name, nodes in readers.items():
        if len(nodes) < 2:
            continue
        for node in nodes:
            copy = f"{name}__{node.name}"
            graph.initializer.append(numpy_helper.from_array(const[name].copy(), copy))
            node.input[1] = copy
            rewired.append(node.name)
    return sorted(rewired)


def int8_onnx(path: Path) -> Path:
    """``model.int8.onnx`` beside ``path``: ONNX Runtime's dynamic int8 quantisation of the
    graph's MatMul weights, written once (an export removes it with the rest)."""
    out = path.with_name("model.int8.onnx")
    if not out.is_file() or out.stat().st_mtime < path.stat().st_mtime:
        import logging

        import onnx
        from onnxruntime.quantization import QuantType, quantize_dynamic

        tmp = path.with_name(".model.int8.onnx.tmp")
        source = path
        model = onnx.load(str(path))
        if unshare_gemm_weights(model):
            source = path.with_name(".model.unshared.onnx.tmp")
            onnx.save(model, str(source))
        logging.disable(logging.WARNING)  # its advice to pre-process is for static quantisation
        try:
            # 7-bit weights (reduce_range): with full 8-bit int8 weights and uint8 activations
            # the x86 u8s8 kernels can saturate their 16-bit pair sums; seen on this project's
            # CPU with onnxruntime 1.32 as errors of 25% of the output on a 4x4 MatMul
            # (tests/deploy/test_predict.py::test_int8_of_a_weight_two_gemms_share)
            quantize_dynamic(str(source), str(tmp), weight_type=QuantType.QInt8, reduce_range=True)
        finally:
            logging.disable(logging.NOTSET)
            if source != path:
                source.unlink(missing_ok=True)
        tmp.replace(out)
    return out


def write_predictions(preds: Sequence[Prediction], out: Path) -> Path:
    """``.csv`` (top-k flattened into columns) or ``.jsonl``."""
    rows = [p.as_dict() for p in preds]
    if out.suffix == ".jsonl":
        out.write_text("".join(json.dumps(r) + "\n" for r in rows))
        return out
    if out.suffix != ".csv":
        raise UserError(f"--out must end in .csv or .jsonl, got {out}")
    flat = []
    for r in rows:
        f = {k: v for k, v in r.items() if k != "top"}
        for i, t in enumerate(r["top"], 1):
            f[f"top{i}"], f[f"top{i}_probability"] = t["class"], t["probability"]
        flat.append(f)
    keys: list[str] = []
    for f in flat:
        keys += [k for k in f if k not in keys]
    with out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(flat)
    return out


def spec_inputs(spec: dict[str, Any]) -> tuple[int, int, int, str | None, list[str]]:
    """What a predictor reads from an export's spec: ``(image_size, vision_frames,
    touch_frames, task, class_names)`` (for :class:`OnnxPredictor` and ``Predictor`` alike)."""
    kw = spec["kwargs"]
    inp = spec.get("input") or {}
    n = int(spec.get("num_classes") or kw["num_classes"])
    return (
        int(inp.get("image_size", kw["img_size"])),
        int(inp.get("vision_frames", kw["vision_frames"])),
        int(inp.get("touch_frames", kw["touch_frames"])),
        spec.get("task"),
        list(spec.get("class_names") or [str(i) for i in range(n)]),
    )


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """``fn(*args, **kwargs)`` and the seconds it took."""
    import time

    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


class OnnxPredictor:
    """An export's ``model.onnx`` under ONNX Runtime, with the export's class names, frame counts
    and preprocessing; the same ``__call__``, ``predict_batch``, ``stream`` as ``Predictor``."""

    runtime = "onnxruntime"

    def __init__(self, export: Path, spec: dict[str, Any], precision: str = "fp32") -> None:
        ort = optional_module("onnxruntime", "onnx", "--runtime onnxruntime")
        if precision not in ("fp32", "int8"):
            raise UserError(
                f"--precision {precision} runs under torch only (ONNX Runtime's CPU provider has "
                "no bf16 kernels for these graphs): use --runtime torch, or fp32/int8"
            )
        self.precision = precision
        graph = int8_onnx(export / "model.onnx") if precision == "int8" else export / "model.onnx"
        self.session = ort.InferenceSession(str(graph), providers=["CPUExecutionProvider"])
        self.spec = spec
        self.image_size, self.vision_frames, self.touch_frames, self.task, self.class_names = (
            spec_inputs(spec)
        )
        pre = (spec.get("input") or {}).get("preprocess") or {}
        self.background = str(pre.get("background", "none"))
        stats = pre.get("stats") or {m: (MEAN, STD) for m in ("vision", "touch")}
        self.stats = {
            m: (
                np.asarray(stats[m][0], np.float32).reshape(3, 1, 1),
                np.asarray(stats[m][1], np.float32).reshape(3, 1, 1),
            )
            for m in ("vision", "touch")
        }
        self.touch_background: np.ndarray | None = None
        if self.background == "file":
            from safetensors.numpy import load_file

            weights = load_file(str(export / "model.safetensors"))
            self.touch_background = weights["preprocess.touch_background"].astype(np.float32)

    @classmethod
    def from_pretrained(cls, path: str | Path, precision: str = "fp32") -> OnnxPredictor:
        """The export at ``path`` (run directory, or export directory) holding ``model.onnx``."""
        from convitac.engine.saved import model_path

        where = model_path(Path(path))
        if not where.is_dir() or not (where / "model.onnx").is_file():
            raise UserError(
                f"--runtime onnxruntime needs an export with model.onnx ({where}); write it with "
                "`convitac export RUN --format onnx`"
            )
        spec = json.loads((where / "config.json").read_text())
        if spec.get("stage") == "pretrain":
            raise UserError(
                f"{path} is a self-supervised pretraining export with no classifier: fit its probe "
                "with `convitac probe RUN` and predict with RUN/probe-*/export"
            )
        return cls(where, spec, precision)

    def inputs(self, frames: np.ndarray, modality: str) -> np.ndarray:
        """(B, N, 3, S, S) uint8 -> the graph's float32 input (as ``data.preprocess`` does it)."""
        f = frames.astype(np.float32)
        if modality == "touch" and self.background != "none":
            bg = f[:, :1] if self.background == "first" else self.touch_background
            assert bg is not None  # read in __init__ for background "file"
            f = np.clip((f - bg) / 255.0 + 0.5, 0, 1)
        else:
            f = f / 255.0
        mean, std = self.stats[modality]
        return np.ascontiguousarray((f - mean) / std, dtype=np.float32)

    def predict_batch(
        self, vision: np.ndarray, touch: np.ndarray, top_k: int = 3
    ) -> list[Prediction]:
        """(B, Nv, 3, S, S), (B, Nt, 3, S, S) uint8 -> one :class:`Prediction` per sample."""
        feeds = {"vision": self.inputs(vision, "vision"), "touch": self.inputs(touch, "touch")}
        logits = self.session.run(None, feeds)[0].astype(np.float64)
        z = np.exp(logits - logits.max(1, keepdims=True))
        return self.to_predictions(z / z.sum(1, keepdims=True), top_k)

    def to_predictions(self, probs: np.ndarray, top_k: int = 3) -> list[Prediction]:
        k = min(top_k, probs.shape[1])
        out = []
        for row in probs:
            order = np.argsort(-row, kind="stable")[:k]
            top = [(self.class_names[int(j)], float(row[j])) for j in order]
            out.append(Prediction(int(order[0]), self.class_names[int(order[0])], top[0][1], top))
        return out

    def __call__(self, vision_frames: Any, touch_frames: Any, top_k: int = 3) -> Prediction:
        v = as_frames(vision_frames, self.image_size, self.vision_frames, "vision")
        t = as_frames(touch_frames, self.image_size, self.touch_frames, "touch")
        return self.predict_batch(v[None], t[None], top_k)[0]

    def stream(self, stride: int = 1, top_k: int = 3, cache: bool = True) -> WindowStream:
        """Sliding windows over pushed frame pairs (each window through the whole graph)."""
        return WindowStream(self, stride, top_k)


class WindowStream:
    """``push(vision_frame, touch_frame)`` keeps the last ``Nv`` / ``Nt`` frames and returns a
    prediction of the window each ``stride`` pushes once it is full (the windowed model's)."""

    cached = False

    def __init__(self, predictor: Any, stride: int = 1, top_k: int = 3) -> None:
        if stride < 1:
            raise UserError(f"stride must be >= 1, got {stride}")
        self.p, self.stride, self.top_k = predictor, stride, top_k
        self.vision: collections.deque[np.ndarray] = collections.deque(
            maxlen=predictor.vision_frames
        )
        self.touch: collections.deque[np.ndarray] = collections.deque(maxlen=predictor.touch_frames)
        self.pushed = 0

    def push(self, vision_frame: Any, touch_frame: Any) -> Prediction | None:
        self.vision.append(as_frames(vision_frame, self.p.image_size, 1, "vision frame")[0])
        self.touch.append(as_frames(touch_frame, self.p.image_size, 1, "touch frame")[0])
        self.pushed += 1
        need = max(self.p.vision_frames, self.p.touch_frames)
        if self.pushed < need or (self.pushed - need) % self.stride:
            return None
        pred = self.p.predict_batch(
            np.stack(self.vision)[None], np.stack(self.touch)[None], self.top_k
        )[0]
        pred.source = {"frame": self.pushed - 1}
        return pred


def uses_onnxruntime(path: str | Path, runtime: str, precision: str, device: str = "cpu") -> bool:
    """Whether ``runtime`` means ONNX Runtime for the model at ``path`` (``auto``: an export with
    ``model.onnx``, onnxruntime installed, the CPU, a precision it runs), decided without torch."""
    import importlib.util

    if runtime == "onnxruntime":
        return True
    if runtime != "auto" or precision == "bf16" or device != "cpu":
        return False
    from convitac.engine.saved import model_path

    try:
        where = model_path(Path(path))
    except UserError:
        return False
    return (
        where.is_dir()
        and (where / "model.onnx").is_file()
        and importlib.util.find_spec("onnxruntime") is not None
    )
