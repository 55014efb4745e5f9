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


def folders_of(tuned: str | Path | Sequence[str | Path]) -> list[str | Path]:
    """``--tuned``'s value as a list: one folder, or the several given."""
    return [tuned] if isinstance(tuned, (str, Path)) else list(tuned)


def tuned_spaces(folders: str | Path | Sequence[str | Path]) -> list[dict[str, Any]]:
    """Every space tuned into ``folders`` (``OUT/*/best.json`` of each; one folder per searched
    task, say), all with the same number of finished trials (an equal budget), or an error that
    names the budgets. Each record gains ``label``: its space's name, prefixed by its folder when
    several folders are given (two tasks' searches of one family share the space's name)."""
    many = folders_of(folders)
    if not many:
        raise UserError("--tuned: no folder given (a `convitac tune --out` folder)")
    resolved = [Path(f).resolve() for f in many]
    twice = sorted({str(r) for r in resolved if resolved.count(r) > 1})
    if twice:
        raise UserError(f"--tuned: {', '.join(twice)} given twice: name each folder once")
    found: list[dict[str, Any]] = []
    for folder in map(Path, many):
        if not folder.is_dir():
            raise UserError(f"--tuned {folder}: not a directory (a `convitac tune --out` folder)")
        these = [read_best(f) for f in sorted(folder.glob("*/best.json"))]
        if not these:
            raise UserError(
                f"--tuned {folder}: neither one space's folder (OUT/SPACE/best.json) nor a "
                "`convitac tune --out` folder (OUT/*/best.json); has its search finished a trial?"
            )
        for info in these:
            info["label"] = f"{folder.name}/{info['space']}" if len(many) > 1 else info["space"]
        found += these
    labels = [i["label"] for i in found]
    if len(set(labels)) < len(labels):
        raise UserError(
            f"--tuned {' '.join(map(str, many))}: two folders share a name "
            f"({sorted({x for x in labels if labels.count(x) > 1})}), which labels their spaces "
            "in the README: give each task's search its own folder name"
        )
    budgets = {i["label"]: i["finished_trials"] for i in found}
    if len(set(budgets.values())) > 1:
        raise UserError(
            f"--tuned {' '.join(map(str, many))}: the spaces had unequal tuning budgets "
            f"({budgets} finished trials): rerun `convitac tune` with one --trials for all of them"
        )
    return found


def match_space(
    spaces: Sequence[dict[str, Any]], family: str, cfg: Config
) -> dict[str, Any] | None:
    """The tuned space a row of ``family`` whose cell config is ``cfg`` takes: the same family,
    every override of the space equal in ``cfg``; a space searched on the cell's own task
    (``cfg.data.task``) before any searched on another, however specific; then the most such
    overrides winning (so a row without conditioning takes the ``model.conditioning: none``
    space, its CEC rows and their controls the other). Where the family has no fitting search on
    the cell's task, the first folder given wins among equally specific ones of other tasks (the
    README names the cell); two equally specific fits searched on one task are an error.
    ``None`` when no space fits."""
    from convitac.config import iter_fields

    values = {key: value for key, _, value, _ in iter_fields(cfg)}
    fits = [
        s for s in spaces
        if s["family"] == family
        and all(values.get(k, object()) == v for k, v in (s.get("space_overrides") or {}).items())
    ]  # fmt: skip
    own = [s for s in fits if s.get("task") == cfg.data.task]
    fits = own or fits  # another task's search only where this task has none of the family
    if not fits:
        return None
    fits.sort(key=lambda s: -len(s.get("space_overrides") or {}))  # stable: folder order kept
    top = len(fits[0].get("space_overrides") or {})
    tied = [s for s in fits[1:] if len(s.get("space_overrides") or {}) == top]
    same = [s for s in tied if s.get("task") == fits[0].get("task")]
    if same:
        a, b = fits[0].get("label", fits[0]["space"]), same[0].get("label", same[0]["space"])
        raise UserError(
            f"--tuned: spaces {a} and {b}, both searched on {fits[0].get('task')}, fit a {family} "
            f"row on {cfg.data.task} equally: keep one of them"
        )
    return fits[0]


def take_space(
    cfg: Config,
    family: str,
    spaces: Sequence[dict[str, Any]],
    own: dict[str, Any],
    taken: Taken | None = None,
    row: str | None = None,
) -> str | None:
    """``cfg`` (a table row's or study variant's cell) given the tuned overrides of the space of
    ``family`` that fits it (:func:`match_space`), then its ``own`` overrides again, since they
    define the row; returns the space's label, ``None`` (``cfg`` untouched) when none fits.
    ``taken`` (with the ``row``'s name) records which space each (row, task) took."""
    task = cfg.data.task
    info = match_space(spaces, family, cfg)
    if taken is not None and row is not None:
        taken.add(row, task, info)
    if info is None:
        return None
    apply(cfg, info["overrides"])
    for key, value in own.items():
        override(cfg, key, value)
    return str(info.get("label", info["space"]))


class Taken:
    """Which tuned space each row (or study variant) took on each task: the README's account,
    including the cells that took a configuration searched on another task."""

    def __init__(self) -> None:
        self.cells: dict[tuple[str, str], dict[str, Any] | None] = {}

    def add(self, row: str, task: str, info: dict[str, Any] | None) -> None:
        self.cells[(row, task)] = info

    def used(self) -> dict[str, str | None]:
        """Row -> the label(s) of the spaces it took (``; ``-joined), ``None`` for none."""
        out: dict[str, list[str]] = {}
        for (row, _), info in self.cells.items():
            labels = out.setdefault(row, [])
            if info is not None and (label := str(info.get("label", info["space"]))) not in labels:
                labels.append(label)
        return {row: "; ".join(labels) or None for row, labels in out.items()}

    def borrowed(self) -> dict[str, dict[str, list[str]]]:
        """Cell task -> searched task -> the rows that took a space searched on that other task."""
        out: dict[str, dict[str, list[str]]] = {}
        for (row, task), info in self.cells.items():
            searched = info.get("task") if info is not None else None
            if searched and searched != task:
                rows = out.setdefault(task, {}).setdefault(str(searched), [])
                if row not in rows:
                    rows.append(row)
        return out


def family_of(model_name: str) -> str:
    """The tuning family (a ``tables`` row's ``model``) of a registered model name, the inverse
    of ``tables.model_name``'s sizes: ``convitac_*`` -> ``convitac``, ``vtfsa_micro`` and
    ``test_vtfsa`` -> ``vtfsa``."""
    name = model_name.removeprefix("test_")
    return "convitac" if name.startswith("convitac") else name.removesuffix("_micro")


def untuned_warning(
    tuned: str | Path | Sequence[str | Path], used: dict[str, str | None], what: str = "rows"
) -> str:
    """The line printed before anything runs when ``--tuned DIR`` has no space for some rows (or
    study variants): they would otherwise run the preset's recipe with only the README to say
    so, after hours. Empty when every one found its space."""
    untuned = [r for r, sp in used.items() if not sp]
    if not untuned:
        return ""
    many = folders_of(tuned)
    where = ", ".join(map(str, many))
    return (
        f"note: {where} {'has' if len(many) == 1 else 'have'} no tuned space of the family of the {what} {'; '.join(untuned)}: "
        "they run untuned (search them with `convitac tune --space ...`, or expect the README "
        "to list them as untuned)"
    )


def tuned_note(
    tuned: str | Path | Sequence[str | Path],
    spaces: Sequence[dict[str, Any]],
    used: dict[str, str | None],
    what: str = "Rows",
    borrowed: dict[str, dict[str, list[str]]] | None = None,
) -> str:
    """The Markdown that says which tuned space each row (or study variant) took, and which none;
    ``borrowed`` (:meth:`Taken.borrowed`) names the cells that took a configuration searched on
    another task, so nobody reads them as searched on theirs."""
    from convitac.experiments.paths import relative_to_project

    many = folders_of(tuned)
    where = ", ".join(f"`{relative_to_project(t)}`" for t in many)  # as typed in the project
    lines = ["", f"Tuned configurations from {where} (`convitac tune`, val only):", ""]
    for s in spaces:
        on = f" on `{s['task']}`" if s.get("task") else ""
        lines.append(
            f"- `{s.get('label', s['space'])}` ({s['family']}): {s['finished_trials']} finished "
            f"trials{on}, best val {s['value']:.3f} (trial {s['trial']}): "
            + ", ".join(f"`{k}={v}`" for k, v in sorted(s["overrides"].items()))
        )
    noun = "column" if what == "Rows" else "task"
    if borrowed:
        lines.append("")
        for task, by in borrowed.items():
            for on, rows in by.items():
                lines.append(
                    f"In the `{task}` {noun}, {'; '.join(rows)} "
                    f"{'takes' if len(rows) == 1 else 'take'} the configuration searched on "
                    f"`{on}`'s val: no search on `{task}` that fits "
                    f"{'it' if len(rows) == 1 else 'them'} was given."
                )
    took = {r: sp for r, sp in used.items() if sp}
    lines.append("")
    lines.append(
        f"{what} and the space they took: "
        + (
            "; ".join(
                f"{r}: " + ", ".join(f"`{x}`" for x in sp.split("; ")) for r, sp in took.items()
            )
            or "none"
        )
    )
    untuned = [r for r, sp in used.items() if not sp]
    if untuned:
        lines.append("")
        lines.append(
            f"Untuned {what.lower()} (no tuned space of their family): " + "; ".join(untuned)
        )
    return "\n".join(lines) + "\n"
