"""The inputs of ``convitac predict``: a manifest, a camera + tactile video pair and per-frame
labels, read without torch, for either runtime.

The functions take a predictor, :class:`~convitac.deploy.runtime.OnnxPredictor` or
:class:`~convitac.deploy.predict.Predictor` (its frame counts, image size, task and class
names, and ``stream``), so ``predict --runtime onnxruntime`` answers on every input form
without importing torch (a test runs each in a fresh process and checks ``sys.modules``).
:func:`score` is the accuracy and confusion matrix of labelled predictions, in numpy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from convitac.data.decode import image_to_frame, read_image
from convitac.deploy.runtime import Prediction
from convitac.errors import DataError, UserError

Predictor = Any  # a Predictor or an OnnxPredictor: the same attributes and methods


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


def score(
    preds: list[Prediction], gold: list[int | None], names: list[str]
) -> tuple[float, int, str] | None:
    """Accuracy on the labelled inputs, their count and the confusion matrix as text (rows =
    true class), or None when no input has a label."""
    from convitac.engine.confusion import format_confusion

    known = [(p.label, g) for p, g in zip(preds, gold, strict=False) if g is not None]
    if not known:
        return None
    k = len(names)
    pred, true = np.asarray(known, dtype=np.int64).T
    cm = np.bincount(true * k + pred, minlength=k * k).reshape(k, k)
    return float(np.trace(cm) / cm.sum()), len(known), format_confusion(cm.tolist(), names)
