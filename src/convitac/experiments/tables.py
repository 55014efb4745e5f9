"""``convitac tables``: the paper's Tables I-V as commands, over seeds, selected on val.

Each table is a YAML file in ``convitac/configs/tables/`` listing its rows (a model plus config
overrides, and for ConViTac the contrastive encoder: ``dino``, ``vit`` or ``cnn``), its columns per
dataset (a task, and the paper column it corresponds to), the paper's numbers, and ``pairs``: the
comparisons a claim needs besides the reference row (Table V: each fusion with CEC against itself
without and against its controls), paired over seeds like the reference. A budget
(``budgets.yaml``: ``smoke``, ``demo``, ``paper``) picks the registered sizes and the schedule.
A new row is a config change.

How a cell runs (one seed, one row, one column), with the study runner's protocol:

- the data of a seed is built once (the synthetic world's seed, its object split and every
  initialisation change with the seed); every row of the seed sees the identical splits;
- ConViTac rows train with :func:`convitac.engine.train.train` after a Stage 1 that is run once
  per distinct contrastive setting and seed (``encoder: dino`` adds DINO self-distillation before
  SimCLR); supervised baselines train the same way; self-supervised baselines are pretrained once
  per seed and probed per column (:mod:`convitac.engine.probe`);
- ``best.ckpt`` (or the probe's epoch) is chosen on val and test is scored once;
- a preset's ``model.kwargs`` are arguments of its own model (ConViTac's), so baseline rows start
  without them (a baseline row's arguments go in the row's ``overrides``).

Identical cells of different tables (Table I's ConViTac is Table III's DINO row) are run once:
every cell and Stage 1 is a job keyed by the hash of its resolved config
(:mod:`~convitac.experiments.launch`) whose result lands in the store ``DIR/cells/``
(:mod:`~convitac.experiments.store`); a rerun computes only what is missing, and jobs may run in
parallel processes or as cluster jobs. Every cell trains the budget's whole schedule
(``train.epochs``, the learning-rate schedule spanning it; early stopping only when a budget or an
override sets ``train.patience``) and keeps its best-val checkpoint; its best epoch and the epochs
it ran are recorded, and a cell whose best epoch falls in the first tenth of its run is marked
"not trained" (†) in the Markdown and hatched in the plot. The self-supervised probes keep their
published schedule (``probe.*``: 100 epochs for MViTac's). Output per table:
``table_N.csv`` (seed x row x column), ``table_N.md``, ``table_N.png``; and ``DIR/README.md``
with the command, versions, seeds and wall time.
"""

from __future__ import annotations

import copy
import platform
import sys
import textwrap
import time
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from convitac.config import Config, build_config, override, validate
from convitac.errors import UserError, read_text
from convitac.experiments.launch import Launch, execute, jobs_for
from convitac.experiments.stats import holm, holm_threshold, mean_std, not_trained, paired
from convitac.experiments.stats import stage1_alignment as _stage1_alignment
from convitac.experiments.stats import stage1_untrained as _stage1_untrained
from convitac.experiments.stats import stage1_warning as _stage1_warning
from convitac.experiments.store import ResultStore
from convitac.progress import progress as progress_bar

TABLE_IDS = (1, 2, 3, 4, 5)
DATASETS = ("synthetic", "touch_and_go", "objectfolder_real", "feeling_of_success")
# The protocol each real dataset's columns use (BASELINES.md): Touch and Go's published lists,
# ObjectFolder Real's random 70/30 by object, Feeling of Success's MViTac 32/8 objects.
PROTOCOLS = {
    "touch_and_go": {"data.protocol": "default"},
    "objectfolder_real": {"data.protocol": "default"},
    "feeling_of_success": {"data.protocol": "mvitac"},
}
CSV_COLUMNS = [
    "table",
    "seed",
    "row",
    "column",
    "dataset",
    "task",
    "val_accuracy",
    "test_accuracy",
    "test_macro_f1",
    "test_chance",
    "best_test_over_epochs",
    "best_epoch",
    "epochs_run",
    "not_trained",
    "touch_swapped_accuracy",
    "vision_swapped_accuracy",
    "touch_mean_accuracy",
    "vision_mean_accuracy",
    "wall_s",
    "stage1_val_nt_xent",
    "stage1_val_nt_xent_chance",
    "stage1_val_perm_p",
    "stage1_val_captured",
    "stage1_val_label_captured",
    "stage1_not_trained",
    "stage1_transductive",
    "cell",
]


def _read_yaml(name: str) -> dict[str, Any]:
    text = resources.files("convitac.configs").joinpath(f"tables/{name}.yaml").read_text()
    return yaml.safe_load(text)


def load_table(table: int | str | Path) -> dict[str, Any]:
    """A table definition: a shipped number (1-5) or the path of a YAML file of the same form."""
    path = Path(str(table))
    spec = yaml.safe_load(read_text(path)) if path.suffix in (".yaml", ".yml") else None
    if spec is None:
        if not str(table).isdigit() or int(str(table)) not in TABLE_IDS:
            raise UserError(
                f"--table must be one of {TABLE_IDS}, all, or a YAML path; got {table!r}"
            )
        spec = _read_yaml(f"table_{int(str(table))}")
        spec["id"] = int(str(table))
    spec.setdefault("id", path.stem)
    for key in ("title", "rows", "columns", "reference"):
        if key not in spec:
            raise UserError(f"table {table}: missing {key!r}")
    names = [r["name"] for r in spec["rows"]]
    if spec["reference"] not in names:
        raise UserError(f"table {table}: reference {spec['reference']!r} is not a row ({names})")
    for pair in spec.get("pairs") or []:
        if not (isinstance(pair, list) and len(pair) == 2 and all(p in names for p in pair)):
            raise UserError(
                f"table {table}: every entry of 'pairs' must be [row, row] of its rows ({names}), "
                f"got {pair!r}"
            )
    return spec


def select_tasks(spec: dict[str, Any], data: str, tasks: Sequence[str] | None) -> dict[str, Any]:
    """``spec`` with the columns on ``data`` narrowed to ``tasks`` (a table left without a column
    on ``data`` is then skipped like a table that never had one)."""
    if tasks is None or data not in spec["columns"]:
        return spec
    spec = copy.deepcopy(spec)
    kept = [c for c in spec["columns"][data] if c["task"] in tasks]
    if kept:
        spec["columns"][data] = kept
    else:
        del spec["columns"][data]
    return spec


def load_budget(name: str) -> dict[str, Any]:
    budgets = _read_yaml("budgets")
    if name not in budgets:
        raise UserError(f"--budget must be one of {sorted(budgets)}, got {name!r}")
    return budgets[name]


def model_name(row: dict[str, Any], budget: dict[str, Any]) -> str:
    """The registered model a row runs under a budget (``vt_cmc`` -> ``test_vt_cmc`` for smoke)."""
    if row["model"] == "convitac":
        return str(budget["convitac"])
    size = budget["size"]
    return {"": row["model"], "micro": f"{row['model']}_micro", "test": f"test_{row['model']}"}[
        size
    ]


def cell_config(
    base: Config, row: dict[str, Any], column: dict[str, Any], budget: dict[str, Any], seed: int
) -> Config:
    """The resolved config of one cell: base, row, column, seed."""
    c = copy.deepcopy(base)
    override(c, "model.name", model_name(row, budget))
    if row["model"] != "convitac":
        # ``model.kwargs`` are factory arguments of the preset's model (the sim preset's ViT
        # ``patch_size``); a baseline row brings its own, in its overrides.
        override(c, "model.kwargs", {})
    if row["model"] == "convitac":
        enc = row.get("encoder")
        if enc is not None:
            override(c, "contrastive.encoder", budget["encoders"][enc])
            override(c, "contrastive.dino_epochs", budget["dino_epochs"] if enc == "dino" else 0)
            override(c, "model.conditioning", "both")
    for key, value in (row.get("overrides") or {}).items():
        override(c, key, value)
    override(c, "data.task", column["task"])
    for key in ("synthetic.seed", "data.split_seed", "run.seed"):
        override(c, key, seed)
    return c


def base_config(
    data: str, budget: dict[str, Any], preset: str | None, overrides: dict[str, Any] | None
) -> tuple[Config, str, dict[str, Any]]:
    """The config every cell of ``data`` starts from under ``budget`` (``tables`` and ``tune``):
    the preset (default ``demo`` on the synthetic world, else the dataset's), the budget's
    schedule, the dataset's split protocol and ``overrides``. Returns ``(config, preset name, the
    overrides applied)``."""
    if data not in DATASETS:
        raise UserError(f"--data must be one of {DATASETS}, got {data!r}")
    base_name = preset or ("demo" if data == "synthetic" else data)
    over = dict(budget.get("overrides") or {})
    if data == "synthetic" and preset is None:
        over.update(budget.get("synthetic") or {})
    over.update(PROTOCOLS.get(data, {}))
    over.update(overrides or {})
    over = {k: v for k, v in over.items() if v is not None or k.startswith(("probe.", "train."))}
    base = build_config(base_name, over)
    if base.data.dataset != data:
        raise UserError(
            f"--config {base_name} is a {base.data.dataset} config (data.dataset), but --data is "
            f"{data}"
        )
    base.run.progress = False
    return base, base_name, over


def run_tables(
    tables: Sequence[int | str],
    data: str,
    seeds: Sequence[int],
    budget_name: str,
    out: str | Path,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    command: str | None = None,
    launch: Launch | None = None,
    tasks: Sequence[str] | None = None,
    preset: str | None = None,
    tuned: str | Path | Sequence[str | Path] | None = None,
) -> dict[str, Any]:
    """Run (or finish) the tables; returns ``{"files", "summaries", "wall_s"}``.

    ``tasks`` keeps only the columns of those tasks (``None``: every column), so a part of the
    tables can be run, and later the rest into the same ``out``: finished cells are reused.
    ``preset`` is the config the cells start from (a preset name or YAML path; default ``demo``
    on the synthetic world, else the dataset's preset), e.g. ``sim`` for the sim world. The
    budget's schedule applies on top of it; the budget's ``synthetic`` sizes (the demo world's)
    only when no preset is given, since a preset brings its own world. ``tuned`` (a ``convitac
    tune --out`` folder, or one per searched task) gives each row the tuned overrides of the space
    that fits it on its column's task (:func:`~convitac.experiments.tuned.match_space`); the README
    lists which, the cells that took another task's search, and the untuned rows.
    """
    if data not in DATASETS:
        raise UserError(f"--data must be one of {DATASETS}, got {data!r}")
    budget = load_budget(budget_name)
    specs = [select_tasks(load_table(t), data, tasks) for t in tables]
    if tasks is not None:
        have = {c["task"] for s in specs for c in s["columns"].get(data, [])}
        missing = [t for t in tasks if t not in have]
        if missing:
            raise UserError(
                f"--tasks {' '.join(missing)}: no column of the tables {list(tables)} on {data} "
                f"has that task (their tasks: {', '.join(sorted(have)) or 'none of those asked'})"
            )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runnable = [s for s in specs if data in s["columns"]]
    for s in specs:
        if s not in runnable:
            print(
                f"table {s['id']}: no {data} column"
                + (f" of the tasks {', '.join(tasks)}" if tasks is not None else "")
                + f" (columns: {', '.join(s['columns'])}); skipped"
            )
    if not runnable:
        raise UserError(f"none of the tables {list(tables)} has a column on {data}")
    base, base_name, over = base_config(data, budget, preset, overrides)
    spaces: list[dict[str, Any]] = []
    if tuned is not None:
        from convitac.experiments.tuned import tuned_spaces

        spaces = tuned_spaces(tuned)
    from convitac.experiments.tuned import Taken

    taken = Taken()  # (row, column task) -> the tuned space it took

    # Every cell, in order: (table spec, row, column, seed, cell key); and the jobs behind them.
    cells = []
    jobs = []
    for s in runnable:
        for seed in seeds:
            for row in s["rows"]:
                for col in s["columns"][data]:
                    c = cell_config(base, row, col, budget, seed)
                    if spaces:
                        c = with_tuned(c, row, spaces, taken)
                    c = validate(c)
                    js = jobs_for(c, f"seed{seed}/{_slug(row['name'])}-{col['task']}")
                    jobs += js
                    cells.append((s, row, col, seed, js[-1].key))
    if tuned is not None and spaces:
        from convitac.experiments.tuned import untuned_warning

        if warning := untuned_warning(tuned, taken.used()):
            print(warning, file=sys.stderr)
    t_start = time.perf_counter()
    bar = progress_bar(
        total=len({j.key for j in jobs}), desc="tables", unit="job", disable=not progress
    )

    def tick(done: int, _: int) -> None:
        bar.n = done
        bar.refresh()

    store = execute(jobs, out, launch, tick)
    bar.close()
    wall = time.perf_counter() - t_start
    files: dict[str, Any] = {}
    summaries = {}
    for s in runnable:
        rows = []
        for spec, row, col, seed, key in cells:
            if spec is not s:
                continue
            r = store.get(key)
            assert r is not None, key  # execute() raised if a job is missing
            rows.append(
                {
                    "table": s["id"],
                    "seed": seed,
                    "row": row["name"],
                    "column": col["task"],
                    "dataset": data,
                    **{k: r.get(k) for k in CSV_COLUMNS[5:] if k != "cell"},
                    "task": col["task"],
                    "not_trained": int(not_trained(r.get("best_epoch"), r.get("epochs_run"))),
                    "cell": key,
                }
            )
        summary = summarize_table(s, rows, data)
        summaries[s["id"]] = summary
        stem = out / f"table_{s['id']}"
        _write_csv(stem.with_suffix(".csv"), rows)
        stem.with_suffix(".md").write_text(format_table(s, summary, data, budget_name, seeds))
        files[s["id"]] = {
            "csv": stem.with_suffix(".csv"),
            "md": stem.with_suffix(".md"),
            "png": plot_table(s, summary, data, stem.with_suffix(".png")),
        }
    readme = out / "README.md"
    text = _readme(
        runnable, data, seeds, budget_name, budget, base_name, over, wall, store, command
    )
    if tuned is not None:
        from convitac.experiments.tuned import tuned_note

        text += tuned_note(tuned, spaces, taken.used(), borrowed=taken.borrowed())
    readme.write_text(text)
    files["readme"] = readme
    return {"files": files, "summaries": summaries, "wall_s": wall}


def with_tuned(
    cfg: Config, row: dict[str, Any], spaces: list[dict[str, Any]], taken: Any
) -> Config:
    """``cfg`` with the tuned overrides of the space that fits ``row`` on its column's task (the
    row's own overrides applied again after them: they define the row); ``taken`` (a
    :class:`~convitac.experiments.tuned.Taken`) records it."""
    from convitac.experiments.tuned import take_space

    take_space(cfg, row["model"], spaces, row.get("overrides") or {}, taken, row["name"])
    return cfg


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    import csv

    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _paired_family(
    by: dict[tuple[str, str, int], dict[str, Any]],
    seeds: Sequence[int],
    task: str,
    pairs: Sequence[Sequence[str]],
) -> list[tuple[str, str, Any, float]]:
    """Paired test-accuracy differences ``a - b`` over the seeds both rows have, Holm over the family.

    A pair with no common seed is left out (and so does not count in the correction).
    """
    found = []
    for a, b in pairs:
        both = [s for s in seeds if (a, task, s) in by and (b, task, s) in by]
        if both:
            d = paired(
                [float(by[a, task, s]["test_accuracy"]) for s in both],
                [float(by[b, task, s]["test_accuracy"]) for s in both],
            )
            found.append((a, b, d))
    adjusted = holm([d.p for _, _, d in found])
    return [(a, b, d, p_adj) for (a, b, d), p_adj in zip(found, adjusted, strict=True)]


RESULT_KEYS = (
    "val_accuracy",
    "test_accuracy",
    "test_macro_f1",
    "best_epoch",
    "best_test_over_epochs",
)


def same_controls(
    spec: dict[str, Any], by: dict[tuple[str, str, int], dict[str, Any]], task: str
) -> dict[str, str]:
    """Rows that are one control computed more than once, mapped to the first of them.

    Two rows are the same control when they set the same (non-empty) overrides and their results
    are identical on every seed of the column (e.g. the random-frozen-trunk probes of VT CMC, SSVTP
    and MViTac where the three share one trunk architecture): shown once, counted once.
    """

    def results(name: str) -> tuple[Any, ...] | None:
        cells = sorted((s, by[n, t, s]) for n, t, s in by if n == name and t == task)
        if not cells:
            return None
        return tuple((s, *(r.get(k) for k in RESULT_KEYS)) for s, r in cells)

    alias: dict[str, str] = {}
    kept: list[dict[str, Any]] = []
    for row in spec["rows"]:
        over = row.get("overrides") or {}
        mine = results(row["name"]) if over else None
        first = next(
            (k for k in kept if (k.get("overrides") or {}) == over and results(k["name"]) == mine),
            None,
        ) if mine is not None else None  # fmt: skip
        if first is not None and row["name"] != spec["reference"]:
            alias[row["name"]] = first["name"]
        else:
            kept.append(row)
    return alias


def column_family(
    spec: dict[str, Any], alias: dict[str, str]
) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """One column's comparisons, each once: every row (a control once) against the reference,
    then the table's ``pairs`` that are not already in it (a pair naming a repeated control is
    read with its first row). Returns ``(versus reference, other pairs)``."""
    ref = spec["reference"]
    versus = [(r["name"], ref) for r in spec["rows"] if r["name"] != ref and r["name"] not in alias]
    seen = {frozenset(p) for p in versus}
    others = []
    for a, b in spec.get("pairs") or []:
        a, b = alias.get(a, a), alias.get(b, b)
        if a == b or frozenset((a, b)) in seen:
            continue
        seen.add(frozenset((a, b)))
        others.append((a, b))
    return versus, others


def summarize_table(spec: dict[str, Any], rows: list[dict[str, Any]], data: str) -> dict[str, Any]:
    """Per (row, column): mean ± std over seeds, the best epochs, the cells that did not train, and
    the paired differences. Each column is one Holm family: every row against the reference and
    the table's other pairs, each comparison once, a repeated control once (:func:`same_controls`)."""
    by = {(r["row"], r["column"], int(r["seed"])): r for r in rows}
    seeds = sorted({int(r["seed"]) for r in rows})
    ref = spec["reference"]
    out: dict[str, Any] = {"cells": {}, "chance": {}, "seeds": seeds, "alias": {}, "family": {}}
    out["stage1_untrained"] = _stage1_untrained(rows)  # cells whose CEC's encoder did not train
    out["stage1_alignment"] = _stage1_alignment(rows)  # the encoders' permutation test, ceiling
    for col in spec["columns"][data]:
        task = col["task"]
        chance = [float(by[k]["test_chance"]) for k in by if k[1] == task and k[0] == ref]
        out["chance"][task] = mean_std(chance) if chance else None
        for row in spec["rows"]:
            name = row["name"]
            mine = [by[name, task, s] for s in seeds if (name, task, s) in by]
            if not mine:
                continue
            entry: dict[str, Any] = {
                "k": len(mine),
                "test": mean_std([float(r["test_accuracy"]) for r in mine]),
                "val": mean_std([float(r["val_accuracy"]) for r in mine])
                if all(r.get("val_accuracy") is not None for r in mine)
                else None,
                "not_trained": sum(
                    not_trained(r.get("best_epoch"), r.get("epochs_run")) for r in mine
                ),
                "epochs": [(r.get("best_epoch"), r.get("epochs_run")) for r in mine],
            }
            over = [r.get("best_test_over_epochs") for r in mine]
            if all(v is not None for v in over):
                entry["best_test_over_epochs"] = mean_std([float(v) for v in over])  # type: ignore[arg-type]
            out["cells"][name, task] = entry
        alias = same_controls(spec, by, task)
        out["alias"][task] = alias
        versus, others = column_family(spec, alias)
        found = _paired_family(by, seeds, task, versus + others)
        m = sum(d.p == d.p for _, _, d, _ in found)  # a nan p (one seed) is not a test
        k = max((d.k for _, _, d, _ in found), default=0)
        out["family"][task] = {"m": m, "k": k, "t_needed": holm_threshold(k, m)}
        for a, b, d, p_adj in found:
            if (a, b) in versus:
                out["cells"][a, task].update(vs_reference=d, holm=p_adj)
            else:
                out.setdefault("pairs", {})[a, b, task] = {"diff": d, "holm": p_adj}
    return out


def _p(p: float) -> str:
    return "-" if p != p else f"{p:.3f}" if p >= 0.001 else "<0.001"


def _diff(d: Any, p_holm: float) -> str:
    """A paired difference in accuracy points: mean [95% CI] W/T/L p(Holm)."""
    if d.k < 2:
        return f"{100 * d.mean:+.1f} (K=1)"
    return (
        f"{100 * d.mean:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] {d.wtl} "
        f"p(Holm) {_p(p_holm)}"
    )


def _paper(spec: dict[str, Any], row: str, column: dict[str, Any]) -> str:
    value = (spec.get("paper") or {}).get(row, {}).get(column.get("paper"))
    return f"{value:.1f}" if value is not None else "-"


def _mean_cell(e: dict[str, Any]) -> str:
    text = f"{100 * e['test'][0]:.1f} ± {100 * e['test'][1]:.1f}"
    return text + (f" †{e['not_trained']}/{e['k']}" if e.get("not_trained") else "")


def format_table(
    spec: dict[str, Any], summary: dict[str, Any], data: str, budget: str, seeds: Sequence[int]
) -> str:
    cols = spec["columns"][data]
    ref = spec["reference"]
    k = len(summary["seeds"])
    alias = summary.get("alias", {})
    lines = [
        f"# {spec['title']}",
        "",
        f"Data: `{data}`; budget `{budget}`; seeds {', '.join(map(str, seeds))} (K={k}). Test accuracy "
        "% of the checkpoint selected on val, mean ± std over seeds; beside it the paper's number for "
        "the corresponding column, labelled *paper (their data)*: a different dataset and scale, "
        "shown for the ordering, not for the value.",
        "",
    ]
    bad = sum(e.get("not_trained", 0) for e in summary["cells"].values())
    cells_n = sum(e["k"] for e in summary["cells"].values())
    if bad:
        lines += [
            f"**{bad} of {cells_n} cells did not train** (best val epoch in the first 10% of the "
            "epochs run): marked †n/K (n of the K seeds), listed under *Convergence*; they are in "
            "the means and the comparisons, which are not evidence where they rest on them.",
            "",
        ]
    lines += _stage1_warning(summary.get("stage1_untrained"))
    lines += summary.get("stage1_alignment") or []
    head = "| Method |"
    rule = "|---|"
    for c in cols:
        head += f" {c['task']} (ours) | paper (their data: {c.get('paper', '-')}) |"
        rule += "---|---|"
    lines += [head, rule]
    if spec.get("chance"):
        cells = ""
        for c in cols:
            ch = summary["chance"].get(c["task"])
            cells += f" {100 * ch[0]:.1f} | {_paper(spec, 'Chance', c)} |" if ch else " - | - |"
        lines.append("| Chance (ours: test majority class) |" + cells)
    for row in spec["rows"]:
        cells = ""
        for c in cols:
            e = summary["cells"].get((row["name"], c["task"]))
            same = alias.get(c["task"], {}).get(row["name"])
            cells += f" = {same} |" if same else f" {_mean_cell(e)} |" if e else " - |"
            cells += f" {_paper(spec, row['name'], c)} |"
        lines.append(f"| {row['name']} |" + cells)
    fam = summary.get("family", {})
    need = "; ".join(
        f"{c['task']}: m = {fam[c['task']]['m']}, |t| > {_t(fam[c['task']]['t_needed'])}"
        for c in cols
        if c["task"] in fam
    )
    lines += [
        "",
        f"Paired against **{ref}** (row - {ref}, test accuracy points; 95% t interval over seeds; "
        "W/T/L = seeds where the row is ahead / level / behind; p: paired t test, Holm-adjusted "
        "over the column's family: these comparisons and the other pairs below, each once, a "
        "repeated control once). Holm's first step at 0.05 needs this |t|, above which a "
        "comparison passes whatever the others do; below it one can still pass at a later, lower "
        f"step, once every comparison with a smaller p has (K = {k}): {need or '-'}.",
        "",
        "| Method |" + "".join(f" {c['task']} |" for c in cols),
        "|---|" + "---|" * len(cols),
    ]
    for row in spec["rows"]:
        if row["name"] == ref:
            continue
        cells = ""
        for c in cols:
            same = alias.get(c["task"], {}).get(row["name"])
            e = summary["cells"].get((row["name"], c["task"]))
            d = e.get("vs_reference") if e else None
            if same:
                cells += f" = {same} (counted once) |"
            else:
                cells += " - |" if d is None else f" {_diff(d, e.get('holm', float('nan')))} |"
        lines.append(f"| {row['name']} |" + cells)
    pairs: list[tuple[str, str]] = []
    for a, b, _ in summary.get("pairs") or {}:
        if (a, b) not in pairs:
            pairs.append((a, b))
    if pairs:
        lines += [
            "",
            "The table's other comparisons (first - second, test accuracy points, the same "
            "statistics; in the column's Holm family above):",
            "",
            "| Comparison |" + "".join(f" {c['task']} |" for c in cols),
            "|---|" + "---|" * len(cols),
        ]
        for a, b in pairs:
            cells = ""
            for c in cols:
                e = summary["pairs"].get((a, b, c["task"]))
                cells += f" {_diff(e['diff'], e['holm'])} |" if e else " - |"
            lines.append(f"| {a} - {b} |" + cells)
    lines += [
        "",
        "Convergence: best val epoch / epochs run per seed (1-based; † best epoch in the first 10% "
        "of the run: not trained):",
        "",
        "| Method |" + "".join(f" {c['task']} |" for c in cols),
        "|---|" + "---|" * len(cols),
    ]
    for row in spec["rows"]:
        cells = ""
        for c in cols:
            e = summary["cells"].get((row["name"], c["task"]))
            cells += " " + (", ".join(_epochs(b, n) for b, n in e["epochs"]) if e else "-") + " |"
        lines.append(f"| {row['name']} |" + cells)
    over = [
        (row["name"], c["task"], summary["cells"][row["name"], c["task"]]["best_test_over_epochs"])
        for row in spec["rows"]
        for c in cols
        if "best_test_over_epochs" in summary["cells"].get((row["name"], c["task"]), {})
    ]
    if over:
        lines += [
            "",
            "Best test accuracy over probe epochs (selected on test: the protocol the published "
            "baseline numbers used; not comparable with the val-selected numbers above): "
            + "; ".join(f"{r} {t} {100 * v[0]:.1f}" for r, t, v in over),
        ]
    val_rows = [
        f"{row['name']} {c['task']} {100 * summary['cells'][row['name'], c['task']]['val'][0]:.1f}"
        for row in spec["rows"]
        for c in cols
        if (row["name"], c["task"]) in summary["cells"]
        and summary["cells"][row["name"], c["task"]]["val"]
    ]
    if val_rows:
        lines += ["", "Val accuracy (what selected the checkpoints), mean: " + "; ".join(val_rows)]
    for note in spec.get("notes") or []:
        lines += ["", f"Note: {note}"]
    return "\n".join(lines) + "\n"


def _t(x: float) -> str:
    return "-" if x != x or x == float("inf") else f"{x:.2f}"


def _epochs(best: Any, run: Any) -> str:
    if best in (None, "") or run in (None, ""):
        return "?"
    mark = " †" if not_trained(best, run) else ""
    return f"{int(float(best)) + 1}/{int(float(run))}{mark}"


def plot_table(spec: dict[str, Any], summary: dict[str, Any], data: str, path: Path) -> Path:
    """Grouped bars (one group per column, one bar per row), error bars = std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c["task"] for c in spec["columns"][data]]
    rows = [r["name"] for r in spec["rows"]]
    width = 0.8 / max(1, len(rows))
    # the bars' width grows with rows x columns; the legend sits to their right, outside the axes
    bars_w = 1.0 + 0.5 * len(cols) * max(1, len(rows)) * 0.45
    fig, ax = plt.subplots(figsize=(bars_w + 3.2, 3.8), dpi=110)
    for i, name in enumerate(rows):
        xs, ys, es, hatch = [], [], [], []
        for j, task in enumerate(cols):
            e = summary["cells"].get((name, task))
            if e:
                xs.append(j + (i - (len(rows) - 1) / 2) * width)
                ys.append(100 * e["test"][0])
                es.append(100 * e["test"][1])
                hatch.append("xx" if e.get("not_trained") else "")
        # tab10 repeats after 10 rows (Table V has 12): then tab20, one colour per row
        colour = plt.get_cmap("tab10" if len(rows) <= 10 else "tab20")(i % 20)
        bars = ax.bar(xs, ys, width, yerr=es, capsize=2, label=name, color=colour)
        for bar, h in zip(bars, hatch, strict=True):  # cells that did not train: hatched
            bar.set_hatch(h)
    for j, task in enumerate(cols):
        ch = summary["chance"].get(task)
        if ch:
            ax.hlines(100 * ch[0], j - 0.45, j + 0.45, colors="k", linestyles=":", lw=1)
    ax.set_xticks(range(len(cols)), cols)
    ax.set_ylabel("test accuracy % (val-selected)")
    title = textwrap.fill(spec["title"], width=max(40, int(14 * bars_w)))
    ax.set_title(
        f"{title}\n{data}, K={len(summary['seeds'])} seeds, dotted: majority class, hatched: "
        "not trained on some seed",
        fontsize=8,
    )
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _readme(
    specs: list[dict[str, Any]],
    data: str,
    seeds: Sequence[int],
    budget_name: str,
    budget: dict[str, Any],
    preset: str,
    over: dict[str, Any],
    wall: float,
    store: ResultStore,
    command: str | None,
) -> str:
    import torch

    from convitac.engine.loop import git_sha
    from convitac.experiments.paths import relative_command, relative_values
    from convitac.version import __version__

    finished = store.rows()
    over = relative_values(over)  # the README's paths as typed in the project
    cell_s = sum(float(r["wall_s"]) for r in finished.values())
    lines = [
        f"# Tables {', '.join(str(s['id']) for s in specs)} on `{data}` (budget `{budget_name}`)",
        "",
        "Command:",
        "",
        "```",
        relative_command(command)
        or f"convitac tables --table {' '.join(str(s['id']) for s in specs)} --data {data} "
        f"--seeds {' '.join(map(str, seeds))} --budget {budget_name}",
        "```",
        "",
        f"- seeds: {', '.join(map(str, seeds))}",
        f"- budget: {budget.get('description', '')}",
        f"- overrides applied to the `{preset}` preset: "
        + ", ".join(f"`{k}={v}`" for k, v in over.items()),
        f"- wall time of this invocation: {wall:.0f} s; jobs in the store: {len(finished)}, "
        f"{cell_s:.0f} s of job time in all (a resumed run reuses finished jobs)",
        f"- convitac {__version__} (git {git_sha()[:12]}), torch {torch.__version__}, "
        f"python {sys.version.split()[0]}, {platform.platform()}",
        "",
        "Files: "
        + ", ".join(f"`table_{s['id']}.md` / `.csv` / `.png`" for s in specs)
        + "; `cells/` (every finished job, one JSON file each); `runs/` (every run directory).",
    ]
    return "\n".join(lines) + "\n"
