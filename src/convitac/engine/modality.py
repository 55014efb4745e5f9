"""Modality use: which stream a fused model reads, measured on a split and during training.

- :func:`reliance`: accuracy and macro-F1 with one modality's frames taken from another sample of
  the split (a seeded derangement: every sample gets some other sample's frames) and with one
  modality replaced by its mean frame over the split. A model that reads both streams loses
  accuracy either way; one that reads only the camera keeps it when touch is swapped.
- :func:`encoder_pair` and :func:`grad_norms`: the gradient norm that reaches each modality's
  encoder in a training step (their ratio, touch / vision, is logged per epoch).
- :func:`attention_mass`: for CEC over ``concat`` fusion (the one fusion whose keys are a
  modality's own tokens: the first half vision, the second touch), the share of CEC's attention
  on each modality's keys, averaged over the split.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from convitac.data.loader import BatchLoader
from convitac.data.preprocess import model_inputs
from convitac.data.sample import collate

MODALITIES = ("vision", "touch")


def derangement(n: int, seed: int = 0) -> np.ndarray:
    """A permutation of ``range(n)`` that moves every index (``n >= 2``): sample ``i`` gets sample
    ``out[i]``'s frames, never its own."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    out = np.empty(n, dtype=np.int64)
    out[order] = np.roll(order, 1)
    return out


class ModalityView:
    """``dataset`` with one modality's frames changed: taken from sample ``source[i]`` (a swap), or
    replaced by ``mean`` (one frame sequence, broadcast). Batches keep their labels and index."""

    def __init__(
        self,
        dataset: Any,
        modality: str,
        source: np.ndarray | None = None,
        mean: torch.Tensor | None = None,
    ) -> None:
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        self.dataset, self.modality, self.source, self.mean = dataset, modality, source, mean

    def __len__(self) -> int:
        return len(self.dataset)

    def _batch(self, idx: np.ndarray) -> dict[str, Any]:
        get = getattr(self.dataset, "get_batch", None)
        if get is not None:
            return dict(get(idx))
        batch = collate([self.dataset[int(i)] for i in idx])
        batch["index"] = torch.as_tensor(np.asarray(idx))
        return batch

    def get_batch(self, idx: np.ndarray) -> dict[str, Any]:
        idx = np.asarray(idx)
        batch = self._batch(idx)
        if self.source is not None:
            batch[self.modality] = self._batch(self.source[idx])[self.modality]
        elif self.mean is not None:
            frames = batch[self.modality]
            batch[self.modality] = self.mean.to(frames.dtype).expand_as(frames).clone()
        return batch


def mean_frames(dataset: Any, modality: str, batch_size: int = 256) -> torch.Tensor:
    """The split's mean frame sequence of ``modality`` (N, 3, H, W), rounded to the frames' dtype."""
    total: torch.Tensor | None = None
    n = 0
    dtype = torch.uint8
    for batch in BatchLoader(dataset, batch_size):
        frames = batch[modality]
        dtype = frames.dtype
        s = frames.double().sum(0)
        total = s if total is None else total + s
        n += frames.shape[0]
    assert total is not None, "an empty split"
    mean = total / max(n, 1)
    return mean.round().to(dtype) if not dtype.is_floating_point else mean.to(dtype)


def reliance(
    model: Any,
    dataset: Any,
    task: str,
    num_classes: int,
    device: torch.device | str = "cpu",
    autocast_dtype: torch.dtype | None = None,
    seed: int = 0,
    true: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Accuracy and macro-F1 of ``model`` on ``dataset`` as it is and with each modality swapped
    (another sample's frames, a derangement seeded with ``seed``) or replaced by its mean frame.

    Scored with :func:`~convitac.engine.evaluate.score`, the function of every reported number
    (frozen ``E^c`` tokens are recomputed from the changed inputs). ``true`` is the unchanged
    split's metrics when already computed. Returns ``{"true", "touch_swapped", "vision_swapped",
    "touch_mean", "vision_mean"}`` each ``{"accuracy", "macro_f1"}``, plus ``seed`` and the drops
    ``touch_swap_drop`` / ``vision_swap_drop`` (true accuracy minus swapped).
    """
    from convitac.engine.evaluate import score

    if len(dataset) < 2:
        raise ValueError("reliance needs at least 2 samples to swap a modality between them")

    def metrics(ds: Any) -> dict[str, float]:
        m = score(model, ds, task, num_classes, device, autocast_dtype)
        return {"accuracy": float(m["accuracy"]), "macro_f1": float(m["macro_f1"])}

    other = derangement(len(dataset), seed)
    out: dict[str, Any] = {
        "true": {k: float(true[k]) for k in ("accuracy", "macro_f1")} if true else metrics(dataset)
    }
    for m in MODALITIES:
        out[f"{m}_swapped"] = metrics(ModalityView(dataset, m, source=other))
        out[f"{m}_mean"] = metrics(ModalityView(dataset, m, mean=mean_frames(dataset, m)))
    for m in MODALITIES:
        out[f"{m}_swap_drop"] = out["true"]["accuracy"] - out[f"{m}_swapped"]["accuracy"]
    out["seed"] = seed
    return out


def score_splits(
    model: Any,
    splits: dict[str, Any],
    task: str,
    num_classes: int,
    device: torch.device | str = "cpu",
    autocast_dtype: torch.dtype | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """What every trained model reports, computed one way for ``train`` and the probes:
    ``{"val", "test"}`` (:func:`score`, ``None`` for a split that is absent) and, for a split of
    more than one sample, its modality use (``val_reliance`` and ``reliance``: val's is what a
    remedy is chosen on, test's is reported)."""
    from convitac.engine.evaluate import score

    out: dict[str, Any] = {"val": None, "test": None}
    for name in ("val", "test"):
        if name in splits:
            out[name] = score(model, splits[name], task, num_classes, device, autocast_dtype)
    for name, key in (("val", "val_reliance"), ("test", "reliance")):
        if out[name] is not None and len(splits[name]) > 1:
            out[key] = reliance(
                model, splits[name], task, num_classes, device, autocast_dtype, seed, out[name]
            )
    return out


def reliance_line(rel: dict[str, Any]) -> str:
    """One line for a log: test accuracy as it is and with each modality changed."""
    t = rel["true"]["accuracy"]
    parts = [
        f"{name.replace('_', ' ')} {rel[name]['accuracy']:.3f} ({rel[name]['accuracy'] - t:+.3f})"
        for name in ("touch_swapped", "vision_swapped", "touch_mean", "vision_mean")
    ]
    return (
        f"modality use (accuracy {t:.3f}; touch or vision from another sample, or its mean frame): "
        + ", ".join(parts)
    )


def reliance_columns(rel: dict[str, Any] | None, prefix: str = "") -> dict[str, float | None]:
    """The flat columns ``study`` and ``tables`` rows carry (``prefix`` ``val_`` for val's)."""
    keys = ("touch_swapped", "vision_swapped", "touch_mean", "vision_mean")
    if not rel:
        return {f"{prefix}{k}_accuracy": None for k in keys}
    return {f"{prefix}{k}_accuracy": float(rel[k]["accuracy"]) for k in keys}


def encoder_pair(model: Any) -> tuple[torch.nn.Module, torch.nn.Module] | None:
    """The (vision, touch) encoders of a two-encoder model (ConViTac's ``*_encoder``, the CNN
    baselines' ``*_trunk``), unwrapped from Fabric or DDP; ``None`` for a one-encoder model."""
    raw = getattr(model, "module", model)
    raw = getattr(raw, "_forward_module", raw)
    raw = getattr(raw, "module", raw)
    for v, t in (("vision_encoder", "touch_encoder"), ("vision_trunk", "touch_trunk")):
        if isinstance(getattr(raw, v, None), torch.nn.Module) and isinstance(
            getattr(raw, t, None), torch.nn.Module
        ):
            return getattr(raw, v), getattr(raw, t)
    return None


def grad_norms(pair: tuple[torch.nn.Module, torch.nn.Module]) -> dict[str, float]:
    """The L2 norm of the gradients on each encoder's parameters after a backward pass (before
    clipping), and ``grad_ratio_touch_vision`` (left out when the vision norm is 0)."""
    out = {}
    for name, enc in zip(MODALITIES, pair, strict=True):
        grads = [p.grad.detach().float().norm() for p in enc.parameters() if p.grad is not None]
        out[f"grad_norm_{name}"] = float(torch.stack(grads).norm()) if grads else 0.0
    v = out["grad_norm_vision"]
    if v > 0:
        out["grad_ratio_touch_vision"] = out["grad_norm_touch"] / v
    return out


def concat_cec(model: Any) -> bool:
    """Whether CEC attends over ``concat`` fusion's tokens (vision first, touch second)."""
    from convitac.models.fusion import ConcatFusion

    raw = getattr(model, "module", model)
    raw = getattr(raw, "_forward_module", raw)
    return getattr(raw, "cec", None) is not None and isinstance(
        getattr(raw, "fusion", None), ConcatFusion
    )


@torch.no_grad()
def attention_mass(
    model: Any,
    dataset: Any,
    device: torch.device | str = "cpu",
    autocast_dtype: torch.dtype | None = None,
    tokens: torch.Tensor | None = None,
    batch_size: int = 64,
) -> dict[str, float] | None:
    """The mean share of CEC's attention on each modality's keys over ``dataset``:
    ``{"attention_vision", "attention_touch"}`` (they sum to 1), or ``None`` where the keys are
    not one modality's own (no CEC, or ``add`` / ``sws`` fusion, whose tokens mix both)."""
    if not concat_cec(model):
        return None
    raw = getattr(model, "module", model)
    raw = getattr(raw, "_forward_module", raw)
    device = torch.device(device)
    was = raw.training
    raw.eval()
    total, n = 0.0, 0
    for batch in BatchLoader(dataset, batch_size):
        v = model_inputs(raw, batch["vision"].to(device), "vision")
        t = model_inputs(raw, batch["touch"].to(device), "touch")
        tok = tokens[batch["index"]].to(device) if tokens is not None else None
        with torch.autocast(
            device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None
        ):
            _, attn = raw.forward_features(v, t, tok, return_attention=True)
        keys = attn.shape[-1]
        a = attn.float()
        # (B, heads, Lq): the share on the touch keys (per_modality attention sums to 1 per half)
        touch = a[..., keys // 2 :].sum(-1) / a.sum(-1)
        total += float(touch.mean((1, 2)).sum())
        n += attn.shape[0]
    raw.train(was)
    share = total / max(n, 1)
    return {"attention_vision": 1.0 - share, "attention_touch": share}


# ---- remedies applied in the training step ------------------------------------------------------
def modality_drop_codes(n: int, share: float, seed: int, epoch: int) -> np.ndarray:
    """Per sample of an ``n``-sample training split, for one epoch: 0 keeps both modalities, 1
    masks the vision tokens, 2 the touch tokens. Exactly ``round(share * n)`` samples are masked
    (alternately vision and touch over a seeded permutation), a new draw each epoch."""
    codes = np.zeros(n, dtype=np.int64)
    k = int(round(share * n))
    if k:
        chosen = np.random.default_rng([seed, epoch, 0x6D64]).permutation(n)[:k]
        codes[chosen[0::2]] = 1
        codes[chosen[1::2]] = 2
    return codes


def ogm_coefficients(
    aux: dict[str, torch.Tensor], labels: torch.Tensor, alpha: float
) -> dict[str, float]:
    """OGM-GE's coefficients (Peng et al., CVPR 2022, Eq. 10, as in its released ``main.py``) from
    each modality's unimodal logits: the score ``s_m`` is the batch's summed softmax probability
    of the true class, ``rho = s_vision / s_touch``; the dominant modality (``rho > 1``: vision,
    else touch with ``1 / rho``) gets ``1 - tanh(alpha * rho)``, the other 1."""
    s = {
        m: float(aux[m].detach().float().softmax(1).gather(1, labels[:, None]).sum())
        for m in MODALITIES
    }
    r = s["vision"] / max(s["touch"], 1e-12)
    out = {"vision": 1.0, "touch": 1.0}
    if r > 1:
        out["vision"] = 1.0 - float(np.tanh(alpha * r))
    else:  # the released code's else branch: rho <= 1 modulates the touch side
        out["touch"] = 1.0 - float(np.tanh(alpha / max(r, 1e-12)))
    return out


def ogm_weights(encoder: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The parameters OGM-GE modulates in one encoder. The released code touches the 4-D weights
    only: a ResNet's convolution kernels, none of its biases or BatchNorm parameters. A ViT's
    counterpart is its weight matrices and kernels (ndim 2 or 4: the patch projection, attention
    and MLP weights), without biases, norms, the position table or class tokens."""
    return [p for p in encoder.parameters() if p.ndim in (2, 4)]


def modulate(
    pair: tuple[torch.nn.Module, torch.nn.Module], coeffs: dict[str, float], noise: bool
) -> None:
    """OGM-GE's step on each encoder's weights (:func:`ogm_weights`): the gradient scaled by the
    modality's coefficient, plus, with ``noise`` (its generalisation enhancement), Gaussian noise
    on *both* encoders whose spread is the gradient's standard deviation before the scaling (the
    released code reads ``parms.grad.std()`` before it reassigns the gradient)."""
    for name, enc in zip(MODALITIES, pair, strict=True):
        c = coeffs[name]
        if c == 1.0 and not noise:
            continue
        for p in ogm_weights(enc):
            if p.grad is None:
                continue
            g = p.grad * c
            if noise and p.grad.numel() > 1:
                g = g + torch.randn_like(g) * (float(p.grad.std()) + 1e-8)
            p.grad.copy_(g)
