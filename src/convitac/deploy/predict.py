"""Use a trained model: :class:`Predictor` for arrays, files, manifests and live streams.

``Predictor.from_pretrained(path)`` takes a run directory, a ``best.ckpt`` or an ``export/``
directory; everything it needs (task, class names, image size, frame counts, normalisation)
comes from the model's ``config.json``. Frames go through the same conversion as training
(:func:`convitac.data.decode.image_to_frame`: any mode to RGB, bilinear resize), then the same
scaling, background subtraction and normalisation the model was trained with
(:func:`convitac.data.preprocess.model_inputs`).

``predictor.stream()`` returns a :class:`StreamPredictor`: ``push(vision_frame, touch_frame)``
keeps the last ``Nv`` / ``Nt`` frames and returns a prediction once the window is full (every
``stride`` pushes), computed by the windowed model on that window.

Runtimes (``runtime``): ``torch``, or ``onnxruntime`` for an export holding ``model.onnx``
(``convitac export RUN --format onnx``); ``auto`` (the default) takes ONNX Runtime when that file
is there and the package is installed. Precisions (``precision``): ``fp32``; ``bf16`` (torch,
autocast); ``int8`` (dynamic quantisation of the linear layers: torch's ``quantize_dynamic``, or
ONNX Runtime's, written once beside the export as ``model.int8.onnx``). Preprocessing (scaling,
background, normalisation) runs in torch in every case; the graph takes its output.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import numpy as np
import torch

from convitac.data.preprocess import model_inputs
from convitac.deploy.inputs import (  # the torch-free input readers, shared with OnnxPredictor
    pair_streams,
    predict_videos,
    read_frame_labels,
    read_manifest,
    read_video,
)
from convitac.deploy.runtime import (  # the torch-free pieces, shared with OnnxPredictor
    Prediction,
    as_frames,
    int8_onnx,
    spec_inputs,
    timed,
    unshare_gemm_weights,
    write_predictions,
)
from convitac.errors import UserError

__all__ = [
    "Prediction",
    "Predictor",
    "StreamPredictor",
    "as_frames",
    "int8_onnx",
    "pair_streams",
    "predict_videos",
    "read_frame_labels",
    "read_manifest",
    "read_video",
    "timed",
    "unshare_gemm_weights",
    "write_predictions",
]

RUNTIMES = ("auto", "torch", "onnxruntime")
PRECISIONS = ("fp32", "bf16", "int8")


def resolve_runtime(runtime: str, precision: str, onnx_file: Path | None, device: str) -> str:
    """The runtime ``auto`` means here, or the one asked for, checked."""
    from convitac.data.decode import optional_module

    if runtime not in RUNTIMES:
        raise UserError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    if precision not in PRECISIONS:
        raise UserError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if runtime == "auto":
        import importlib.util

        usable = (
            onnx_file is not None
            and onnx_file.is_file()
            and importlib.util.find_spec("onnxruntime") is not None
            and torch.device(device).type == "cpu"
            and precision != "bf16"
        )
        return "onnxruntime" if usable else "torch"
    if runtime == "onnxruntime":
        if onnx_file is None or not onnx_file.is_file():
            raise UserError(
                f"--runtime onnxruntime needs an export with model.onnx ({onnx_file or 'a checkpoint has none'}); "
                "write it with `convitac export RUN --format onnx`"
            )
        if precision == "bf16":
            raise UserError(
                "--precision bf16 runs under torch only (ONNX Runtime's CPU provider has no bf16 "
                "kernels for these graphs): use --runtime torch, or fp32/int8 under onnxruntime"
            )
        optional_module("onnxruntime", "onnx", "--runtime onnxruntime")
    return runtime


class Predictor:
    """A trained model and what it needs to read inputs; see the module docstring."""

    def __init__(
        self,
        model: torch.nn.Module,
        spec: dict[str, Any],
        device: str = "cpu",
        runtime: str = "torch",
        precision: str = "fp32",
        onnx_file: Path | None = None,
    ) -> None:
        from convitac.models.speed import attention_kernel, set_attention, set_patch_embed

        self.runtime = resolve_runtime(runtime, precision, onnx_file, device)
        self.precision = precision
        self.session: Any = None
        if self.runtime == "onnxruntime":
            import onnxruntime as ort

            assert onnx_file is not None
            graph = int8_onnx(onnx_file) if precision == "int8" else onnx_file
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = torch.get_num_threads()
            self.session = ort.InferenceSession(
                str(graph), opts, providers=["CPUExecutionProvider"]
            )
        elif precision == "int8":
            import warnings

            with warnings.catch_warnings():  # torch marks its int8 tensor kernels deprecated
                warnings.simplefilter("ignore")
                model = torch.ao.quantization.quantize_dynamic(
                    model.eval(), {torch.nn.Linear}, dtype=torch.qint8
                )
        self.model = model.eval().to(device)
        kind = torch.device(device).type
        set_attention(self.model, attention_kernel("auto", kind, None, False), include_cec=False)
        if kind == "cpu":
            set_patch_embed(self.model, "matmul")
        self.device = torch.device(device)
        self.spec = spec
        self.image_size, self.vision_frames, self.touch_frames, self.task, self.class_names = (
            spec_inputs(spec)
        )

    @classmethod
    def from_pretrained(
        cls, path: str | Path, device: str = "cpu", runtime: str = "auto", precision: str = "fp32"
    ) -> Predictor:
        """The model at ``path`` (run, checkpoint or export directory) under ``runtime``
        (``auto``: ONNX Runtime where the export holds ``model.onnx``) at ``precision``."""
        from convitac.engine.checkpoint import load_model_and_spec
        from convitac.engine.saved import model_path

        where = model_path(Path(path))
        model, spec = load_model_and_spec(where)
        if spec.get("stage") == "pretrain":
            raise UserError(
                f"{path} is a self-supervised pretraining export with no classifier: fit its probe "
                "with `convitac probe RUN` and predict with RUN/probe-*/export"
            )
        onnx_file = where / "model.onnx" if where.is_dir() else None
        return cls(model, spec, device, runtime, precision, onnx_file)

    def logits(self, vision: torch.Tensor, touch: torch.Tensor) -> torch.Tensor:
        """Normalised (B, Nv, 3, S, S), (B, Nt, 3, S, S) floats -> (B, classes) float logits,
        under this predictor's runtime and precision."""
        if self.session is not None:
            out = self.session.run(
                None, {"vision": vision.cpu().numpy(), "touch": touch.cpu().numpy()}
            )[0]
            return torch.from_numpy(out)
        if self.precision == "bf16":
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return self.model(vision, touch).float()
        return self.model(vision, touch).float()

    @torch.no_grad()
    def predict_batch(
        self, vision: np.ndarray, touch: np.ndarray, top_k: int = 3
    ) -> list[Prediction]:
        """(B, Nv, 3, S, S), (B, Nt, 3, S, S) uint8 -> one :class:`Prediction` per sample."""
        v = model_inputs(
            self.model, torch.from_numpy(np.ascontiguousarray(vision)).to(self.device), "vision"
        )
        t = model_inputs(
            self.model, torch.from_numpy(np.ascontiguousarray(touch)).to(self.device), "touch"
        )
        probs = torch.softmax(self.logits(v, t), dim=1).cpu()
        return self.to_predictions(probs, top_k)

    def to_predictions(self, probs: torch.Tensor, top_k: int = 3) -> list[Prediction]:
        """(B, classes) probabilities -> one :class:`Prediction` per row."""
        k = min(top_k, probs.shape[1])
        out = []
        for row in probs:
            p, i = row.topk(k)
            top = [
                (self.class_names[j], float(q)) for q, j in zip(p.tolist(), i.tolist(), strict=True)
            ]
            out.append(Prediction(int(i[0]), self.class_names[int(i[0])], float(p[0]), top))
        return out

    def __call__(self, vision_frames: Any, touch_frames: Any, top_k: int = 3) -> Prediction:
        """One sample: ``Nv`` camera and ``Nt`` tactile frames (arrays, tensors, images or paths)."""
        v = as_frames(vision_frames, self.image_size, self.vision_frames, "vision")
        t = as_frames(touch_frames, self.image_size, self.touch_frames, "touch")
        return self.predict_batch(v[None], t[None], top_k)[0]

    def stream(self, stride: int = 1, top_k: int = 3, cache: bool = True) -> StreamPredictor:
        """A :class:`StreamPredictor`: push frame pairs, get a prediction per full window."""
        return StreamPredictor(self, stride, top_k, cache)


class StreamPredictor:
    """Sliding-window prediction over a live (camera, tactile) frame stream.

    A window of ``N`` frames shares ``N - 1`` with the previous one. For ConViTac the per-frame
    work (each modality's ViT, and the frozen ``E^c`` on that frame) depends on that frame alone,
    so it runs once per frame and its tokens wait in a ring buffer; a prediction then costs one
    frame per encoder plus the frame fusion, CEC's attention and the head. The outputs equal the
    windowed model's (a test). Other models recompute the window (``cached`` is False).
    """

    def __init__(
        self, predictor: Predictor, stride: int = 1, top_k: int = 3, cache: bool = True
    ) -> None:
        if stride < 1:
            raise UserError(f"stride must be >= 1, got {stride}")
        self.p, self.stride, self.top_k = predictor, stride, top_k
        nv, nt = predictor.vision_frames, predictor.touch_frames
        self.vision: collections.deque[np.ndarray] = collections.deque(maxlen=nv)
        self.touch: collections.deque[np.ndarray] = collections.deque(maxlen=nt)
        model = predictor.model
        pre = getattr(model, "preprocess", None)
        first = getattr(pre, "background", "none") == "first"  # each window's own first frame
        if first and cache:
            print(
                "note: this model subtracts each window's first tactile frame, so a stream "
                "recomputes every window (per-frame tokens cannot be reused)"
            )
        if predictor.runtime != "torch" and cache:
            print(
                f"note: under {predictor.runtime} a stream runs each window through the whole "
                "graph (reusing per-frame tokens needs the model's parts: --runtime torch)"
            )
        self.cached = (
            cache
            and not first
            and predictor.runtime == "torch"
            and predictor.precision == "fp32"
            and hasattr(model, "features_from_frame_tokens")
        )
        cec = getattr(model, "cec", None)
        self._cec = cec if cec is not None and cec.cacheable else None
        k = getattr(self._cec, "frames", None) if self._cec is not None else None
        # Ring buffers of per-frame tokens: the ViTs' (P, D) and E^c's (p, Dc) per modality.
        self.tokens: dict[str, collections.deque[torch.Tensor]] = {
            "vision": collections.deque(maxlen=nv),
            "touch": collections.deque(maxlen=nt),
            "cec_vision": collections.deque(maxlen=min(k or nv, nv)),
            "cec_touch": collections.deque(maxlen=min(k or nt, nt)),
        }
        self.pushed = 0

    @torch.no_grad()
    def _encode_frame(self, vision: np.ndarray, touch: np.ndarray) -> None:
        model: Any = self.p.model
        dev = self.p.device
        for mod, frame, enc in (
            ("vision", vision, model.vision_encoder),
            ("touch", touch, model.touch_encoder),
        ):
            x = model_inputs(
                model, torch.from_numpy(np.ascontiguousarray(frame[None, None])).to(dev), mod
            )
            self.tokens[mod].append(enc.frames(x)[:, 0])  # (1, P, D)
            if self._cec is not None and mod in self._cec.modalities:
                self.tokens[f"cec_{mod}"].append(
                    self._cec.encode_frames(x[:, 0], mod)
                )  # (1, p, Dc)

    def push(self, vision_frame: Any, touch_frame: Any) -> Prediction | None:
        """Add one frame pair; a :class:`Prediction` when a full window ends here, else None."""
        v = as_frames(vision_frame, self.p.image_size, 1, "vision frame")[0]
        t = as_frames(touch_frame, self.p.image_size, 1, "touch frame")[0]
        if self.cached:  # the tokens are kept, not the frames
            self._encode_frame(v, t)
        else:
            self.vision.append(v)
            self.touch.append(t)
        self.pushed += 1
        need = max(self.p.vision_frames, self.p.touch_frames)
        if self.pushed < need or (self.pushed - need) % self.stride:
            return None
        if self.cached:
            pred = self._predict_cached()
        else:
            pred = self.p.predict_batch(
                np.stack(self.vision)[None], np.stack(self.touch)[None], self.top_k
            )[0]
        pred.source = {"frame": self.pushed - 1}
        return pred

    @torch.no_grad()
    def _predict_cached(self) -> Prediction:
        model: Any = self.p.model
        vt = torch.stack(list(self.tokens["vision"]), 1)  # (1, Nv, P, D)
        tt = torch.stack(list(self.tokens["touch"]), 1)  # (1, Nt, P, D)
        q = None
        if model.cec is not None and self._cec is None:  # the learned control: parameters
            q = model.cec.encode(vt, tt)
        if self._cec is not None:
            q = torch.cat(
                [torch.cat(list(self.tokens[f"cec_{m}"]), 1) for m in self._cec.modalities], 1
            )  # (1, sum of k*p, Dc), vision then touch
        logits = model.forward_head(model.features_from_frame_tokens(vt, tt, q))
        return self.p.to_predictions(torch.softmax(logits.float(), dim=1).cpu(), self.top_k)[0]
