"""Pretrained backbone weights from an explicit local file, loaded strictly.

Published layouts are read as released: timm and torchvision ResNets (``conv1.weight``,
``layer1.0.bn1.*``, ``fc.*``), timm/ImageNet and DINO ViT-S/16 (``cls_token``, ``pos_embed`` of
``1 + 14*14`` rows, ``blocks.N.attn.qkv.*``). Wrapper prefixes (``module.``, ``backbone.``) and
the container dicts DINO and others save (``state_dict``, ``model``, ``teacher``, ``student``) are
unwrapped; classifier weights (``head.*``, ``fc.*``) are dropped; a ViT position embedding of
another grid is resampled (bicubic, as timm's ``resample_abs_pos_embed``). Anything else missing or
unexpected is an error listing the keys. Nothing is downloaded.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from convitac.errors import MissingFileError, UserError

WRAPPERS = ("state_dict", "model", "teacher", "student")
PREFIXES = ("module.", "backbone.", "model.", "_orig_mod.")
CLASSIFIER = ("head.", "fc.", "classifier.", "head_dist.")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_weights_file(path: str | Path, what: str = "weights", allow: Any = ()) -> Any:
    """The one reader of a weights file: ``.safetensors`` through safetensors, anything else as a
    torch checkpoint with ``weights_only=True`` (``allow``: extra safe globals). A missing, empty,
    truncated or foreign file is a :class:`~convitac.errors.UserError` naming the file and what
    was expected, not a raw ``SafetensorError`` or unpickling traceback."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{what}: no such file {path}")
    if path.stat().st_size == 0:
        raise UserError(f"{what} {path}: the file is empty (0 bytes): an interrupted copy?")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            raise UserError(
                f"{what} {path}: not a readable safetensors file ({e}): a truncated or damaged "
                "file? expected the tensors of a model, as `safetensors.torch.save_file` writes them"
            ) from None
    try:
        with torch.serialization.safe_globals(list(allow)):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (any unreadable file gets the same message)
        raise UserError(
            f"{what} {path}: not a plain-tensor torch checkpoint ({type(e).__name__}: "
            f"{str(e)[:120]}); expected a .safetensors file or a state dict that "
            "torch.load(weights_only=True) reads"
        ) from None


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a ``.safetensors`` or ``weights_only`` torch file, unwrapped and de-prefixed."""
    path = Path(path)
    state: Any = read_weights_file(path, "weights")
    for key in WRAPPERS:
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
            break
    if not isinstance(state, dict):
        raise UserError(f"weights {path}: expected a dict of tensors, got {type(state).__name__}")
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            continue
        changed = True
        while changed:
            changed = False
            for p in PREFIXES:
                if k.startswith(p):
                    k, changed = k[len(p) :], True
        out[k] = v
    return out


def load_backbone_weights(module: nn.Module, path: str | Path) -> dict[str, Any]:
    """Load ``path`` into ``module`` strictly (classifier keys aside); returns a report.

    The report names the file, its SHA-256, the classifier keys dropped and whether the position
    embedding was resampled. Missing, unexpected or wrongly shaped tensors raise ``ValueError``.
    """
    state = read_state_dict(path)
    dropped = sorted(k for k in state if k.startswith(CLASSIFIER))
    state = {k: v for k, v in state.items() if not k.startswith(CLASSIFIER)}
    own = module.state_dict()
    if "cls_token" in state and "cls_token" not in own and "pos_embed" in own:
        # A class-token ViT (timm/ImageNet, DINO) into one without: the patch tokens' weights
        # and their position rows carry over; the class token and its position row are dropped.
        state.pop("cls_token")
        state["pos_embed"] = state["pos_embed"][:, 1:]
        dropped += ["cls_token", "pos_embed[:, 0] (the class token's position)"]
    own_keys = {k for k in own if not k.startswith(CLASSIFIER)}
    missing = sorted(own_keys - set(state))
    unexpected = sorted(set(state) - own_keys)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:5]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:5]})")
        raise UserError(f"weights {path} do not fit {type(module).__name__}: " + "; ".join(parts))
    resampled = None
    if "pos_embed" in own and state["pos_embed"].shape != own["pos_embed"].shape:
        from convitac.models.vit import resample_pos_embed

        prefix = int(getattr(module, "num_prefix_tokens", 0))
        grid = list(getattr(getattr(module, "patch_embed", None), "grid_size", ()))
        old = tuple(state["pos_embed"].shape)
        side = round((old[1] - prefix) ** 0.5)
        if not grid or side * side != old[1] - prefix:
            raise UserError(
                f"weights {path}: pos_embed {old} is not {prefix} prefix token(s) plus a square grid"
            )
        state["pos_embed"] = resample_pos_embed(state["pos_embed"], grid[0], prefix)
        resampled = f"{old} -> {tuple(state['pos_embed'].shape)}"
    shapes = sorted(
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own_keys
        if state[k].shape != own[k].shape
    )
    if shapes:
        raise UserError(
            f"weights {path} do not fit {type(module).__name__}: {len(shapes)} of another shape "
            f"(e.g. {shapes[:3]})"
        )
    module.load_state_dict(state, strict=False)  # classifier keys of `module` keep their init
    return {
        "file": str(Path(path).resolve()),
        "sha256": file_sha256(path),
        "tensors": len(state),
        "dropped": dropped,
        "pos_embed_resampled": resampled,
    }
