"""What ``convitac tune`` wrote, read back: ``best.json`` for ``study --tuned`` and ``tables
--tuned``, and how a tuned space's overrides land on a config (:func:`apply`).

Kept apart from :mod:`~convitac.experiments.tune` (which builds its trials from ``tables``' cells)
so that ``tables`` can read tuned results without importing the tuner or Optuna.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from convitac.config import Config, override
from convitac.errors import UserError


def apply(cfg: Config, overrides: dict[str, Any]) -> Config:
    """Dotted overrides on ``cfg``; ``model.kwargs.NAME`` sets one factory argument."""
    for key, value in overrides.items():
        if key.startswith("model.kwargs."):
            cfg.model.kwargs = {**cfg.model.kwargs, key[len("model.kwargs.") :]: value}
        else:
            override(cfg, key, value)
    return cfg


def read_best(path: str | Path) -> dict[str, Any]:
    """A tune result: ``OUT/SPACE/best.json``, its folder, or the ``best.yaml`` beside it."""
    path = Path(path)
    file = path / "best.json" if path.is_dir() else path.with_name("best.json")
    if not file.is_file():
        raise UserError(f"--tuned {path}: no best.json there (written by `convitac tune`)")
    try:
        info = json.loads(file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"--tuned {file}: not a readable best.json ({e})") from None
    if not isinstance(info, dict) or "overrides" not in info or "family" not in info:
        raise UserError(f"--tuned {file}: not written by `convitac tune` (no family/overrides)")
    if "task" not in info:  # written before best.json recorded it: best.yaml's data.task
        info["task"] = _searched_task(file.with_name("best.yaml"))
    return info


def _searched_task(best_yaml: Path) -> str | None:
    import yaml

    try:
        saved = yaml.safe_load(best_yaml.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return None
    data = saved.get("data") if isinstance(saved, dict) else None
    task = data.get("task") if isinstance(data, dict) else None
    return str(task) if task is not None else None


def tuned_spaces(folder: str | Path) -> list[dict[str, Any]]:
    """Every space tuned into ``folder`` (``OUT/*/best.json``), all with the same number of
    finished trials (an equal budget), or an error that names the budgets."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"--tuned {folder}: not a directory (a `convitac tune --out` folder)")
    found = [read_best(f) for f in sorted(folder.glob("*/best.json"))]
    if not found:
        raise UserError(
            f"--tuned {folder}: neither one space's folder (OUT/SPACE/best.json) nor a "
            "`convitac tune --out` folder (OUT/*/best.json); has its search finished a trial?"
        )
    budgets = {i["space"]: i["finished_trials"] for i in found}
    if len(set(budgets.values())) > 1:
        raise UserError(
            f"--tuned {folder}: the spaces had unequal tuning budgets ({budgets} finished "
            "trials): rerun `convitac tune` with one --trials for all of them"
        )
    return found


def match_space(
    spaces: Sequence[dict[str, Any]], family: str, cfg: Config
) -> dict[str, Any] | None:
    """The tuned space a row of ``family`` whose cell config is ``cfg`` takes: the same family,
    every override of the space equal in ``cfg``, the most such overrides winning (so a row
    without conditioning takes the ``model.conditioning: none`` space, its CEC rows and their
    controls the other); ``None`` when no space fits."""
    from convitac.config import iter_fields

    values = {key: value for key, _, value, _ in iter_fields(cfg)}
    fits = [
        s for s in spaces
        if s["family"] == family
        and all(values.get(k, object()) == v for k, v in (s.get("space_overrides") or {}).items())
    ]  # fmt: skip
    if not fits:
        return None
    fits.sort(key=lambda s: -len(s.get("space_overrides") or {}))
    if len(fits) > 1 and len(fits[0].get("space_overrides") or {}) == len(
        fits[1].get("space_overrides") or {}
    ):
        raise UserError(
            f"--tuned: spaces {fits[0]['space']} and {fits[1]['space']} both fit a {family} row "
            "equally: keep one of them in the folder"
        )
    return fits[0]


def take_space(
    cfg: Config, family: str, spaces: Sequence[dict[str, Any]], own: dict[str, Any]
) -> str | None:
    """``cfg`` (a table row's or study variant's cell) given the tuned overrides of the space of
    ``family`` that fits it (:func:`match_space`), then its ``own`` overrides again, since they
    define the row; returns the space's name, ``None`` (``cfg`` untouched) when none fits."""
    info = match_space(spaces, family, cfg)
    if info is None:
        return None
    apply(cfg, info["overrides"])
    for key, value in own.items():
        override(cfg, key, value)
    return str(info["space"])


def family_of(model_name: str) -> str:
    """The tuning family (a ``tables`` row's ``model``) of a registered model name, the inverse
    of ``tables.model_name``'s sizes: ``convitac_*`` -> ``convitac``, ``vtfsa_micro`` and
    ``test_vtfsa`` -> ``vtfsa``."""
    name = model_name.removeprefix("test_")
    return "convitac" if name.startswith("convitac") else name.removesuffix("_micro")


def untuned_warning(tuned: str | Path, used: dict[str, str | None], what: str = "rows") -> str:
    """The line printed before anything runs when ``--tuned DIR`` has no space for some rows (or
    study variants): they would otherwise run the preset's recipe with only the README to say
    so, after hours. Empty when every one found its space."""
    untuned = [r for r, sp in used.items() if not sp]
    if not untuned:
        return ""
    return (
        f"note: {tuned} has no tuned space of the family of the {what} {'; '.join(untuned)}: "
        "they run untuned (search them with `convitac tune --space ...`, or expect the README "
        "to list them as untuned)"
    )


def tuned_note(
    tuned: str | Path,
    spaces: Sequence[dict[str, Any]],
    used: dict[str, str | None],
    what: str = "Rows",
    tasks: Sequence[str] = (),
) -> str:
    """The Markdown that says which tuned space each row (or study variant) took, and which none;
    ``tasks`` (the columns' or the study's) are compared with the task each space was searched
    on, so a column that takes another task's configuration says so."""
    from convitac.experiments.paths import relative_to_project

    where = relative_to_project(tuned)  # as typed in the project, whatever was given
    lines = ["", f"Tuned configurations from `{where}` (`convitac tune`, val only):", ""]
    for s in spaces:
        on = f" on `{s['task']}`" if s.get("task") else ""
        lines.append(
            f"- `{s['space']}` ({s['family']}): {s['finished_trials']} finished trials{on}, best "
            f"val {s['value']:.3f} (trial {s['trial']}): "
            + ", ".join(f"`{k}={v}`" for k, v in sorted(s["overrides"].items()))
        )
    searched = sorted({str(s["task"]) for s in spaces if s.get("task")})
    other = [t for t in dict.fromkeys(tasks) if searched and t not in searched]
    if other:
        lines.append("")
        names = ", ".join(f"`{t}`" for t in other)
        noun = "column" if what == "Rows" else "task"
        verb = f"{noun} takes" if len(other) == 1 else f"{noun}s take"
        lines.append(
            f"The {names} {verb} the configurations searched on "
            + ", ".join(f"`{t}`" for t in searched)
            + "'s val, not searched again per task."
        )
    took = {r: sp for r, sp in used.items() if sp}
    lines.append("")
    lines.append(
        f"{what} and the space they took: "
        + ("; ".join(f"{r}: `{sp}`" for r, sp in took.items()) or "none")
    )
    untuned = [r for r, sp in used.items() if not sp]
    if untuned:
        lines.append("")
        lines.append(
            f"Untuned {what.lower()} (no tuned space of their family): " + "; ".join(untuned)
        )
    return "\n".join(lines) + "\n"
