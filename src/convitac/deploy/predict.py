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

from convitac.data.decode import image_to_frame, read_image
from convitac.data.preprocess import model_inputs
from convitac.deploy.runtime import (  # the torch-free pieces, shared with OnnxPredictor
    Prediction,
    as_frames,
    int8_onnx,
    spec_inputs,
    timed,
    unshare_gemm_weights,
    write_predictions,
)
from convitac.errors import DataError, UserError

__all__ = [
    "Prediction",
    "Predictor",
    "StreamPredictor",
    "as_frames",
    "int8_onnx",
    "predict_videos",
    "read_manifest",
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
                self.tokens[f"cec_{mod}"].append(self._cec.encode_frames(x[:, 0]))  # (1, p, Dc)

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


# --- inputs of `convitac predict` --------------------------------------------------------------
def read_manifest(
    path: Path, predictor: Predictor, map_classes: bool = False
) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray]:
    """A folder-format manifest (``vision``, ``touch`` columns of ``;``-separated paths, labels
    optional) -> rows, vision (M, Nv, 3, S, S), touch (M, Nt, 3, S, S).

    Read like every manifest (:func:`~convitac.data.formats.folder.open_manifest`). With a label
    column for the model's task, the manifest's declared classes must be the model's (or are
    mapped by name with ``map_classes``), and every label must be one of them.
    """
    from convitac.data.formats.folder import FolderDataset, open_manifest
    from convitac.engine.saved import class_mapping

    if not path.is_file():
        raise DataError(f"no manifest at {path}")
    reader, fh = open_manifest(path, ("vision", "touch"))
    task = predictor.task or ""
    lut = None
    if task in (reader.fieldnames or []):
        try:
            declared = FolderDataset.declared_classes(path).get(task)
        except DataError:  # a predict manifest may lack the training columns: labels only
            declared = None
        lut = class_mapping(predictor.class_names, declared, task, str(path), map_classes)
    rows, vis, tac = [], [], []
    k = len(predictor.class_names)
    with fh:
        for line, raw in enumerate(reader, start=2):
            where = f"{path} row {line}"
            frames = {}
            for mod, count in (
                ("vision", predictor.vision_frames),
                ("touch", predictor.touch_frames),
            ):
                cells = [c.strip() for c in (raw[mod] or "").split(";") if c.strip()]
                if len(cells) != count:
                    raise DataError(
                        f"{where}: {len(cells)} {mod} frame(s), the model takes {count} "
                        f"({predictor.image_size} px, {predictor.vision_frames}+{predictor.touch_frames} frames)"
                    )
                frames[mod] = np.stack(
                    [read_image(path.parent / c, predictor.image_size, f"{where}: ") for c in cells]
                )
            vis.append(frames["vision"])
            tac.append(frames["touch"])
            label = _label(raw.get(task), where, task, k)
            if label is not None and lut is not None:
                label = lut[label]
            rows.append({"row": line, "label": label})
    if not rows:
        raise DataError(f"{path}: no rows")
    return rows, np.stack(vis), np.stack(tac)


def _label(cell: str | None, where: str, task: str, num_classes: int) -> int | None:
    """A label cell: empty or -1 is unknown; anything else must be one of the model's classes."""
    text = (cell or "").strip()
    if text in ("", "-1"):
        return None
    try:
        label = int(text)
    except ValueError:
        raise DataError(
            f"{where}: column {task!r}: expected an integer label, got {text!r}"
        ) from None
    if not 0 <= label < num_classes:
        raise DataError(
            f"{where}: column {task!r}: label {label} is not one of the model's {num_classes} "
            f"{task} classes (0..{num_classes - 1})"
        )
    return label


def read_video(path: Path, size: int) -> tuple[np.ndarray, np.ndarray]:
    """All frames of a video as (T, 3, S, S) uint8 and their times in seconds."""
    from convitac.data.decode import optional_module

    av = optional_module("av", "video", "reading videos")
    if not path.is_file():
        raise DataError(f"no video file at {path}")
    frames: list[np.ndarray] = []
    times: list[float] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                frames.append(image_to_frame(frame.to_image(), size))
                times.append(float(frame.time) if frame.time is not None else len(times))
    except av.error.FFmpegError as e:  # type: ignore[attr-defined]
        raise DataError(f"unreadable video {path}: {e}") from None
    if not frames:
        raise DataError(f"video {path} has no frames")
    return np.stack(frames), np.asarray(times)


def pair_streams(tv: np.ndarray, tt: np.ndarray, how: str) -> np.ndarray:
    """For every camera frame, the index of its tactile frame: same index, or nearest in time."""
    if how == "index":
        return np.arange(min(len(tv), len(tt)))
    if how == "time":
        j = np.searchsorted(tt, tv).clip(1, len(tt) - 1)
        nearer = np.where(np.abs(tt[j - 1] - tv) <= np.abs(tt[j] - tv), j - 1, j)
        return nearer
    raise UserError(f"--pair must be 'index' or 'time', got {how!r}")


def predict_videos(
    predictor: Predictor,
    vision_video: Path,
    touch_video: Path,
    stride: int = 1,
    pair: str = "index",
    top_k: int = 3,
    labels: Path | None = None,
) -> tuple[list[Prediction], list[int | None]]:
    """Sliding windows over two videos (the windowed model): one prediction per window end."""
    vf, tv = read_video(vision_video, predictor.image_size)
    tf, tt = read_video(touch_video, predictor.image_size)
    need = max(predictor.vision_frames, predictor.touch_frames)
    for path, n in ((vision_video, len(vf)), (touch_video, len(tf))):
        if n < need:
            raise DataError(f"video {path} has {n} frame(s); one window of this model needs {need}")
    if pair == "index" and len(vf) != len(tf):
        print(
            f"warning: {vision_video} has {len(vf)} frames and {touch_video} {len(tf)}: paired by "
            f"index, only the first {min(len(vf), len(tf))} are used (--pair time pairs by time)"
        )
    match = pair_streams(tv, tt, pair)
    truth = read_frame_labels(labels, predictor, len(vf)) if labels is not None else {}
    stream = predictor.stream(stride, top_k)
    preds, gold = [], []
    for i, j in enumerate(match):
        pred = stream.push(vf[i][None].transpose(0, 2, 3, 1), tf[j][None].transpose(0, 2, 3, 1))
        if pred is not None:
            pred.source = {"frame": i, "time_s": float(tv[i]), "touch_frame": int(j)}
            preds.append(pred)
            gold.append(truth.get(i))
    return preds, gold


def read_frame_labels(path: Path, predictor: Predictor, num_frames: int) -> dict[int, int]:
    """Per-frame labels of a camera video (``frames.csv``: ``frame`` and a task column): one row
    per frame of the video, labels within the model's classes."""
    from convitac.data.formats.folder import open_manifest

    if not path.is_file():
        raise DataError(f"no labels file at {path}")
    task = predictor.task or ""
    reader, fh = open_manifest(path, ("frame", task))
    truth: dict[int, int] = {}
    rows = 0
    with fh:
        for line, r in enumerate(reader, start=2):
            rows += 1
            where = f"{path} row {line}"
            try:
                frame = int(r["frame"])
            except ValueError:
                raise DataError(
                    f"{where}: column 'frame': expected an integer, got {r['frame']!r}"
                ) from None
            label = _label(r.get(task), where, task, len(predictor.class_names))
            if label is not None:
                truth[frame] = label
    if rows != num_frames:
        raise DataError(
            f"{path} labels {rows} frame(s) but the video has {num_frames}: labels from another "
            "video?"
        )
    return truth
