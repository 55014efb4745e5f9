"""What a saved model needs around it: its run's config, the data it was trained on, a check that
other data fits its inputs, and where a run directory keeps its model.

``convitac eval``, ``explain`` and ``export`` take a run directory, a checkpoint or an export
directory; these functions turn any of them into the model's own context.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from convitac.config import Config, config_from_dict, override
from convitac.errors import MissingFileError, UserError, read_text

DATA_SECTIONS = ("data", "synthetic")


def run_config(checkpoint: Path) -> dict[str, Any]:
    """The resolved config saved in the run directory of ``checkpoint`` (or ``{}``)."""
    import yaml

    base = checkpoint if checkpoint.is_dir() else checkpoint.parent
    for folder in (base, base.parent):
        f = folder / "config.yaml"
        if f.is_file():
            return yaml.safe_load(read_text(f)) or {}
    return {}


def model_path(path: Path) -> Path:
    """A run directory means its export (without one, its ``best.ckpt``); a checkpoint or an
    export directory is taken as is."""
    if not path.is_dir() or (path / "config.json").is_file():
        return path
    if (path / "export" / "config.json").is_file():
        return path / "export"
    if (path / "best.ckpt").is_file():
        return path / "best.ckpt"
    raise MissingFileError(
        f"{path} holds no model: expected an export directory (config.json + model.safetensors), "
        "or a run directory with export/ or best.ckpt"
    )


def use_saved_data(
    cfg: Config, path: Path, given: dict[str, Any], explicit_config: bool, required: bool = True
) -> None:
    """Point ``cfg`` at the data the run of ``path`` was trained on (its ``config.yaml``), with the
    ``data.*``/``synthetic.*`` values ``given`` on top; ``--config`` (``explicit_config``) names the
    data instead. A model with no run config beside it needs one of the two (when ``required``;
    else ``cfg`` is left as it is)."""
    saved = run_config(path)
    flags = [k for k in given if k != "data.task"]
    if required and not saved and not explicit_config and not flags:
        raise UserError(
            f"{path} has no run config.yaml beside it (a copied export?), so the data it was "
            "trained on is unknown: name the data to score with --config PRESET_OR_YAML or "
            "--data.dataset NAME --data.root DIR (and --data.image_size etc.)"
        )
    if saved and not explicit_config:  # the data the model was trained for
        base = config_from_dict({k: v for k, v in saved.items() if k in DATA_SECTIONS})
        for section in DATA_SECTIONS:
            setattr(cfg, section, getattr(base, section))
        for key, value in given.items():
            override(cfg, key, value)


def data_for_model(
    path: Path,
    cfg: Config,
    task: str,
    split: str,
    given: dict[str, Any],
    explicit_config: bool,
    spec: dict[str, Any] | None = None,
    map_classes: bool = False,
) -> dict[str, Any]:
    """The splits a saved model was trained on (its run's config), with the data flags ``given``.

    ``given`` holds the dotted ``data.*`` / ``synthetic.*`` values named on the command line;
    ``explicit_config`` says whether ``--config`` named the data instead. A model with no run
    config beside it (a copied export) needs the data named one of those ways; its inputs must
    match the model's image size and frame counts, and its classes must be the model's classes
    by name and order (``spec``); with ``map_classes`` the data's labels are mapped by name onto
    the model's instead.
    """
    from convitac.data import create_dataset
    from convitac.data.tasks import declared_names, remap_labels, select_task

    use_saved_data(cfg, path, given, explicit_config)
    cfg.data.task = task
    splits, _ = select_task(create_dataset(cfg), task, cfg.data.dataset)
    if split not in splits:
        raise UserError(
            f"no {split!r} split in dataset {cfg.data.dataset!r} (have {sorted(splits)})"
        )
    if spec is not None:
        check_inputs(spec, splits[split][0], f"{cfg.data.dataset}/{split}")
        data_names = declared_names(cfg).get(task)
        lut = class_mapping(
            spec.get("class_names"), data_names, task, cfg.data.dataset, map_classes
        )
        if lut is not None:
            splits = {n: remap_labels(ds, task, lut) for n, ds in splits.items()}
    return splits


def class_mapping(
    model_names: list[str] | None,
    data_names: list[str] | None,
    task: str,
    source: str,
    map_classes: bool = False,
) -> list[int] | None:
    """Check that data labels mean what the model's outputs mean: the same class names in the same
    order. Returns ``None`` when they agree (or either side declares none), else, with
    ``map_classes``, the model's label for each data label (mapped by name); otherwise an error."""
    if not model_names or not data_names or list(model_names) == list(data_names):
        return None
    missing = [n for n in data_names if n not in model_names]
    if not map_classes or missing:
        why = (
            f"the data has class(es) the model does not know: {missing}"
            if missing
            else "the same names in another order (pass --map-classes to map them by name)"
        )
        raise UserError(
            f"{source} declares {len(data_names)} {task} classes {list(data_names)} but the model "
            f"was trained on {len(model_names)}: {list(model_names)}; {why}"
        )
    return [list(model_names).index(n) for n in data_names]


def check_inputs(spec: dict[str, Any], sample: dict[str, Any], source: str) -> None:
    """The data's frame size and counts must be the model's (else a message, not a traceback)."""
    kw = spec.get("kwargs", {})
    inp = spec.get("input") or {}
    want = (
        inp.get("vision_frames", kw.get("vision_frames")),
        inp.get("touch_frames", kw.get("touch_frames")),
        inp.get("image_size", kw.get("img_size")),
    )
    got = (sample["vision"].shape[0], sample["touch"].shape[0], sample["vision"].shape[-1])
    if None in want or tuple(want) == got:
        return
    raise UserError(
        f"{source} gives {got[0]}+{got[1]} frames of {got[2]} px, but the model takes "
        f"{want[0]}+{want[1]} frames of {want[2]} px: set --data.vision_frames {want[0]} "
        f"--data.touch_frames {want[1]} --data.image_size {want[2]}"
    )
