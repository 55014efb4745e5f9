"""Checkpoints (atomic, plain tensors and primitives, ``weights_only=True``) and model export.

A training checkpoint is a dict of state dicts, ``epoch``, ``step_in_epoch``, ``global_step`` and
every RNG state, so ``--run.resume last`` continues exactly. An export is a directory holding
``model.safetensors`` and ``config.json`` (the registered name, its keyword arguments and the
contrastive encoder's layout), loaded by :func:`load_model`.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import random
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from torch import nn

from convitac.errors import MissingFileError, UserError, read_text

PREFIXES = ("module.", "_forward_module.", "_orig_mod.")


def publish(tmp: str | Path, path: str | Path) -> None:
    """Rename a finished temporary file over ``path`` with the mode any new file gets here.

    (Some writers, safetensors among them, create their file as 0600; every file of a run then
    has the same permissions.)
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def atomic_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(obj, tmp)
        publish(tmp, path)
    except (OSError, RuntimeError) as e:
        tmp.unlink(missing_ok=True)  # never leave a partial file behind
        if _no_space(e):
            raise OSError(errno.ENOSPC, f"no space left on the device writing {path}") from None
        raise
    return path


def _no_space(e: BaseException) -> bool:
    """torch reports a full disk as an OSError (ENOSPC) or a RuntimeError from its writer."""
    if isinstance(e, OSError) and e.errno == errno.ENOSPC:
        return True
    text = str(e).lower()
    return "no space left" in text or "unexpected pos" in text or "file write failed" in text


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (safe for untrusted files)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise UserError(f"checkpoint {path} is empty (0 bytes): an interrupted copy or write")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # a disallowed global, or not a torch file at all
        raise UserError(
            f"checkpoint {path} holds Python objects beyond plain tensors and numbers, so it is not "
            "loaded: convitac reads checkpoints with weights_only=True, which never runs code "
            "from the file"
        ) from None
    except (RuntimeError, EOFError, OSError) as e:
        raise UserError(
            f"cannot read checkpoint {path}: {type(e).__name__}: {e}".rstrip(": ")
        ) from None


def rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1])}
    state["python_gauss"] = random.getstate()[2]
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((3, tuple(state["python"]), state.get("python_gauss")))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def filter_state_dict(
    state: dict[str, torch.Tensor], model: nn.Module, strict: bool = True
) -> dict[str, torch.Tensor]:
    """Strip wrapper prefixes (``module.``, ...) and check keys against ``model`` (DINO style).

    Raises a ``ValueError`` listing missing and unexpected keys when ``strict``; otherwise prints them.
    """
    clean = {}
    for k, v in state.items():
        for p in PREFIXES:
            while k.startswith(p):
                k = k[len(p) :]
        clean[k] = v
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(clean)), sorted(set(clean) - expected)
    if missing or unexpected:
        msg = f"state dict mismatch: missing {missing[:8]}{'...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}"
        if strict:
            raise UserError(msg)
        print(msg)
    return {k: v for k, v in clean.items() if k in expected}


# Every file an export directory may hold that convitac wrote: a new export removes them first,
# so nothing of an earlier model (its ONNX graph, its model card) sits beside the new weights.
EXPORT_FILES = (
    "model.safetensors",
    "config.json",
    "README.md",
    "model.onnx",
    "model.onnx.data",
    "model.int8.onnx",
)


def export_model(model: nn.Module, spec: dict[str, Any], out_dir: str | Path) -> Path:
    """Write ``model.safetensors`` + ``config.json`` (``spec`` must rebuild the model) into a
    directory emptied of an earlier export (:data:`EXPORT_FILES`; nothing else is touched)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in EXPORT_FILES:
        (out / name).unlink(missing_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = out / ".model.safetensors.tmp"
    save_file(state, str(tmp))
    publish(tmp, out / "model.safetensors")
    (out / "config.json").write_text(json.dumps(spec, indent=2))
    return out


def write_model_card(
    out_dir: str | Path,
    spec: dict[str, Any],
    val: dict[str, Any] | None = None,
    test: dict[str, Any] | None = None,
    command: str | None = None,
) -> Path:
    """``README.md`` beside ``config.json``: the Hugging Face Hub layout's model card.

    It states the model, task, classes, inputs, the val and test metrics of this checkpoint and
    the command that trained it, so the folder can be uploaded with ``huggingface_hub`` unchanged.
    """
    import sys

    out = Path(out_dir)
    inp = spec.get("input") or {}
    command = command or "convitac " + " ".join(sys.argv[1:])
    lines = [
        "---",
        "library_name: convitac",
        "tags: [visual-tactile, convitac]",
        "---",
        "",
        f"# {spec['name']}: {spec.get('task')}",
        "",
        f"A `convitac` model ({spec['name']}) for **{spec.get('task')}** with "
        f"{spec.get('num_classes')} classes: {', '.join(spec.get('class_names') or [])}.",
        "",
        "## Inputs",
        "",
        f"{inp.get('vision_frames')} camera frames and {inp.get('touch_frames')} tactile frames per "
        f"sample, RGB, resized to {inp.get('image_size')} x {inp.get('image_size')} (bilinear), "
        f"scaled to [0, 1] and normalised with mean {inp.get('mean')} and std {inp.get('std')}.",
        "",
        "## Use",
        "",
        "```python",
        "import convitac",
        "predictor = convitac.Predictor.from_pretrained('THIS_FOLDER')",
        "prediction = predictor(vision_frames, touch_frames)   # uint8 (N, H, W, 3) arrays",
        "```",
        "",
        "or `convitac predict THIS_FOLDER --vision a.png b.png --touch c.png d.png`.",
        "",
        "## Metrics (this checkpoint, selected on val)",
        "",
        "| split | accuracy | macro-F1 | majority class | n |",
        "|---|---|---|---|---|",
    ]
    for name, m in (("val", val), ("test", test)):
        if m:
            lines.append(
                f"| {name} | {m['accuracy']:.4f} | {m['macro_f1']:.4f} | {m['chance']:.4f} | {m['n']} |"
            )
    lines += ["", "## Trained with", "", "```", command, "```", ""]
    path = out / "README.md"
    path.write_text("\n".join(lines))
    return path


def build_from_spec(spec: dict[str, Any]) -> nn.Module:
    """Rebuild a model from an export/checkpoint spec (random weights)."""
    from convitac.models import ContrastiveEncoder, create_model

    kwargs = dict(spec["kwargs"])
    if spec.get("contrastive"):
        c = dict(spec["contrastive"])
        kwargs["contrastive_encoder"] = ContrastiveEncoder(c.pop("arch"), c.pop("timm_name"), **c)
    model = create_model(spec["name"], **kwargs)
    pre = (spec.get("input") or {}).get("preprocess")
    if pre:  # the sensor preprocessing it was trained with (its buffers are in the weights)
        from convitac.data.preprocess import Preprocess

        model.preprocess = Preprocess.from_description(pre)
    return model


def load_model(path: str | os.PathLike[str]) -> nn.Module:
    """Load an export directory, or the model of a training checkpoint (``best.ckpt``)."""
    return load_model_and_spec(path)[0]


def load_model_and_spec(path: str | os.PathLike[str]) -> tuple[nn.Module, dict[str, Any]]:
    """Like :func:`load_model`, also returning the spec (name, kwargs, task, classes)."""
    path = Path(path)
    if path.is_dir():
        cfg_file, weights = path / "config.json", path / "model.safetensors"
        for f in (cfg_file, weights):
            if not f.is_file():
                raise MissingFileError(f"export directory {path} lacks {f.name}")
        try:
            spec = json.loads(read_text(cfg_file))
        except json.JSONDecodeError as e:
            raise UserError(f"{cfg_file} is not valid JSON ({e}): a damaged export?") from None
        if not isinstance(spec, dict) or "name" not in spec or "kwargs" not in spec:
            raise UserError(f"{cfg_file} is not a convitac model config (no 'name' and 'kwargs')")
        model = build_from_spec(spec)
        from convitac.models.weights import read_weights_file

        state = read_weights_file(weights, "exported model")
    else:
        ckpt = load_checkpoint(path)
        if "spec" not in ckpt:
            raise UserError(
                f"checkpoint {path} holds no model spec (is it a contrastive-encoder checkpoint?)"
            )
        spec = ckpt["spec"]
        model = build_from_spec(spec)
        state = ckpt["model"]
    model.load_state_dict(filter_state_dict(state, model))
    return model.eval(), spec


def save_encoder(encoder: nn.Module, out: str | Path) -> Path:
    """Stage-1 output: ``contrastive_encoder.safetensors`` + ``.json`` layout beside it."""
    out = Path(out)
    state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    tmp = out.with_name(f".{out.name}.tmp")
    save_file(state, str(tmp))
    publish(tmp, out)
    out.with_suffix(".json").write_text(json.dumps(encoder.config, indent=2))  # type: ignore[arg-type]
    return out


def load_encoder(path: str | Path) -> Any:
    """Load a Stage-1 contrastive encoder written by :func:`save_encoder` (or a run directory)."""
    from convitac.models import ContrastiveEncoder

    path = Path(path)
    if path.is_dir():
        path = path / "contrastive_encoder.safetensors"
    layout = path.with_suffix(".json")
    for f in (path, layout):
        if not f.is_file():
            raise MissingFileError(
                f"contrastive encoder: no such file {f} (written by `convitac pretrain`)"
            )
    from convitac.errors import read_json

    cfg: Any = read_json(layout, "contrastive encoder record ")
    if not isinstance(cfg, dict) or "arch" not in cfg or "timm_name" not in cfg:
        raise UserError(
            f"contrastive encoder record {layout}: not written by `convitac pretrain` (no arch "
            "and timm_name)"
        )
    encoder = ContrastiveEncoder(cfg.pop("arch"), cfg.pop("timm_name"), **cfg)
    from convitac.models.weights import read_weights_file

    state = read_weights_file(path, "contrastive encoder")
    encoder.load_state_dict(filter_state_dict(state, encoder))
    return encoder
