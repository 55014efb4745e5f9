"""``convitac study``: variants x seeds (x labelled fractions x world sizes), selected on val,
tested once, compared in pairs.

For each seed the world, its object split and every initialisation change with the seed
(``synthetic.seed``, ``data.split_seed`` and ``run.seed`` are all set to it). Within a seed every
variant sees the identical data, schedule and initial weights of its shared parts; Stage 1 is
pretrained once per distinct Stage-1 setting (:func:`~convitac.experiments.launch.stage1_key`:
the data, the contrastive section, the seed) and shared by the variants that use it. Each cell's
``best.ckpt`` is chosen on val and the test split is scored once, on it.

Label efficiency (``label_fractions``): Stage 1 sees every training pair without labels; Stage 2
sees the labels of a class-stratified share of the training objects (``train.label_fraction``),
the same objects for every variant of a seed.

Data scaling (``data_sizes``, the synthetic worlds only): the world is generated at each size,
``synthetic.num_samples`` = n with ``synthetic.num_objects`` scaled alike (the config's samples per
object kept), so every split grows with it and Stage 1 is pretrained on each size's training pairs.
The two axes are the study's data points (:class:`Point`); given both, every pair is run.

Cells are keyed by the hash of their resolved configuration and kept in the results store
(:mod:`~convitac.experiments.store`): a rerun skips what is there, and a rerun under another
configuration computes new cells instead of mixing rows. Outputs in ``out``: ``results.csv``
(one row per cell of this configuration), ``results.md`` (per variant mean ± std; against the
reference, the paired difference with its 95% t interval, W/T/L and Holm-adjusted p), ``study.png``
(test accuracy per variant, one line per seed), ``label_efficiency.png`` (with several fractions),
``data_scaling.png`` (with several sizes),
``study.json`` (command, configuration, code version) and ``runs/`` (every run directory).
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from convitac.config import Config, override, validate
from convitac.errors import UserError
from convitac.experiments.launch import Launch, execute, jobs_for
from convitac.experiments.stats import (
    holm,
    holm_threshold,
    mean_std,
    not_trained,
    paired,
    stage1_alignment,
    stage1_untrained,
    stage1_warning,
)
from convitac.experiments.tuned import (
    Taken,
    family_of,
    folders_of,
    take_space,
    tuned_note,
    tuned_spaces,
    untuned_warning,
)
from convitac.progress import progress as progress_bar

# name -> dotted overrides. The first four are the evidence issue's controls; the rest re-decide
# the design notes of the README on val.
VARIANTS: dict[str, dict[str, Any]] = {
    "no_cec": {"model.conditioning": "none"},
    "learned": {"model.conditioning": "both", "model.conditioning_source": "learned"},
    "random_frozen": {"model.conditioning": "both", "model.conditioning_source": "random_frozen"},
    "cec": {"model.conditioning": "both", "model.conditioning_source": "stage1"},
    # CEC's cheap setting (the fast-by-default issue): E^c on the last frame only, at half size
    "cec_cheap": {"model.conditioning": "both", "model.cec_frames": 1, "model.cec_image_size": 32},
    "cec_full": {
        "model.conditioning": "both",
        "model.cec_frames": None,
        "model.cec_image_size": None,
    },
    "cec_residual": {"model.conditioning": "both", "model.cec_residual": True},
    "cec_per_modality_proj": {"model.conditioning": "both", "model.cec_shared_proj": False},
    "cec_stage1_aug": {"model.conditioning": "both", "contrastive.augment": True},
}

# The study's claims, each ``(a, b)`` read "a - b": the Holm family is these, where both variants
# are in the study (``--hypotheses`` names others). With none of them present, the family is every
# variant against the reference.
HYPOTHESES: tuple[tuple[str, str], ...] = (
    ("cec", "no_cec"),
    ("cec", "learned"),
    ("cec", "random_frozen"),
    ("cec_cheap", "cec"),
)

COLUMNS = [
    "seed",
    "variant",
    "label_fraction",
    "num_samples",
    "num_objects",
    "train_samples",
    "val_accuracy",
    "val_macro_f1",
    "test_accuracy",
    "test_macro_f1",
    "test_chance",
    "best_epoch",
    "epochs_run",
    "not_trained",
    "touch_swapped_accuracy",
    "vision_swapped_accuracy",
    "touch_mean_accuracy",
    "vision_mean_accuracy",
    "val_touch_swapped_accuracy",
    "val_vision_swapped_accuracy",
    "val_touch_mean_accuracy",
    "val_vision_mean_accuracy",
    "params_mib",
    "trainable_mib",
    "wall_s",
    "stage1_s",
    "stage1_val_nt_xent",
    "stage1_val_nt_xent_chance",
    "stage1_val_perm_p",
    "stage1_val_captured",
    "stage1_val_label_captured",
    "stage1_not_trained",
    "stage1_transductive",
    "cell",
]


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``name`` (a built-in) or ``name:key=value,key=value`` (a custom variant)."""
    name, _, spec = text.partition(":")
    name = name.strip()
    if not spec:
        if name not in VARIANTS:
            raise UserError(
                f"unknown variant {name!r}; built-in variants: {', '.join(VARIANTS)} "
                "(or define one as name:section.key=value,...)"
            )
        return name, dict(VARIANTS[name])
    over: dict[str, Any] = {}
    for item in spec.split(","):
        key, eq, value = item.partition("=")
        if not eq or "." not in key:
            raise UserError(f"variant {name!r}: expected section.key=value, got {item!r}")
        over[key.strip()] = value.strip()
    return name, over


def parse_hypothesis(text: str, variants: Sequence[str]) -> tuple[str, str]:
    """``A-B`` (or ``A:B``): the claim that variant A differs from variant B, both in ``variants``."""
    text = text.strip()
    splits = [(text[:i], text[i + 1 :]) for i, ch in enumerate(text) if ch in "-:"]
    found = [
        (a.strip(), b.strip()) for a, b in splits if a.strip() in variants and b.strip() in variants
    ]
    if len(found) != 1 or found[0][0] == found[0][1]:
        raise UserError(
            f"hypothesis {text!r}: expected A-B with two different variants of this study "
            f"({', '.join(variants)})"
        )
    return found[0]


def hypotheses_for(
    variants: Sequence[str], reference: str, given: Sequence[str] | None = None
) -> list[tuple[str, str]]:
    """The study's Holm family: ``given`` (parsed), else the default claims whose variants are
    present, else every variant against ``reference``."""
    if given:
        out = [parse_hypothesis(h, variants) for h in given]
        if len(set(out)) != len(out):
            raise UserError(f"--hypotheses lists a comparison twice: {list(given)}")
        return out
    present = [(a, b) for a, b in HYPOTHESES if a in variants and b in variants]
    return present or [(v, reference) for v in variants if v != reference]


def check_variant(cfg: Config, name: str, over: dict[str, Any]) -> None:
    """A variant's config is valid and builds its model (on the data's shapes), or an error names
    the variant: nothing trains until every variant has passed."""
    import torch

    from convitac.engine.train import model_kwargs
    from convitac.models import create_model

    c = copy.deepcopy(cfg)
    try:
        for key, value in over.items():
            override(c, key, value)
        validate(c)
        s = c.data.image_size
        sample = {
            "vision": torch.zeros(c.data.vision_frames, 3, s, s, dtype=torch.uint8),
            "touch": torch.zeros(c.data.touch_frames, 3, s, s, dtype=torch.uint8),
        }
        create_model(c.model.name, **model_kwargs(c, 2, sample))
    except UserError as e:
        raise UserError(f"variant {name!r}: {e}") from None


def seed_config(cfg: Config, seed: int) -> Config:
    """``cfg`` for one seed: the world, its split and every initialisation follow the seed."""
    c = copy.deepcopy(cfg)
    for key in ("synthetic.seed", "data.split_seed", "run.seed"):
        override(c, key, seed)
    return c


@dataclass(frozen=True)
class Point:
    """One point on the study's data axes: the labelled share of the training objects and, for a
    data-scaling study, the synthetic world's size (``None``: the config's)."""

    fraction: float = 1.0
    samples: int | None = None
    objects: int | None = None

    def apply(self, cfg: Config) -> None:
        override(cfg, "train.label_fraction", self.fraction)
        if self.samples is not None:
            override(cfg, "synthetic.num_samples", self.samples)
            override(cfg, "synthetic.num_objects", self.objects)

    @property
    def suffix(self) -> str:
        """The run name's tail: ``@n800`` for a world size, ``@0.25`` for a labelled share, both
        in that order; none for the config's world with every label."""
        return (f"@n{self.samples}" if self.samples is not None else "") + (
            f"@{self.fraction:g}" if self.fraction < 1 else ""
        )

    @property
    def title(self) -> str:
        parts = []
        if self.samples is not None:
            parts.append(f"a world of {self.samples} samples, {self.objects} objects")
        if self.fraction < 1:
            parts.append(f"labels of {100 * self.fraction:g}% of the training objects")
        return "; ".join(parts)


def data_points(
    cfg: Config, label_fractions: Sequence[float] | None, data_sizes: Sequence[int] | None
) -> list[Point]:
    """Every (world size, labelled share) pair, largest first; the first is the study's headline.
    Without ``label_fractions`` the one share is the config's ``train.label_fraction``.

    A size scales ``synthetic.num_objects`` with ``synthetic.num_samples`` (rounded): the config's
    samples per object at every size, so a bigger world has more objects, not more views of the
    same ones."""
    if label_fractions is None:
        label_fractions = [cfg.train.label_fraction]
    fractions = sorted({float(f) for f in label_fractions}, reverse=True)
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        raise UserError(f"--label-fractions must be in (0, 1], got {list(label_fractions)}")
    if not data_sizes:
        return [Point(f) for f in fractions]
    if cfg.data.dataset != "synthetic":
        raise UserError(
            f"--data-sizes scales the synthetic world; data.dataset is {cfg.data.dataset!r} (a "
            "real dataset has the size it has: use --label-fractions for fewer labels)"
        )
    if any(int(n) != n or n < 1 for n in data_sizes):
        raise UserError(f"--data-sizes must be positive sample counts, got {list(data_sizes)}")
    per_object = cfg.synthetic.num_samples / cfg.synthetic.num_objects
    sizes = sorted({int(n) for n in data_sizes}, reverse=True)
    points = []
    for n, f in itertools.product(sizes, fractions):
        objects = max(1, round(n / per_object))
        points.append(Point(f, n, objects))
    return points


def read_results(path: Path) -> list[dict[str, Any]]:
    """A study's ``results.csv`` with each column's type kept (:func:`~convitac.experiments.results.read_rows`:
    marks as bools, counts as ints, scores as floats, names as text); ``[]`` when it is absent."""
    from convitac.experiments.results import read_rows

    return read_rows(path) if path.is_file() else []


def _write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def run_study(
    cfg: Config,
    variants: Sequence[str],
    seeds: Sequence[int],
    out: str | Path,
    reference: str | None = None,
    progress: bool = True,
    label_fractions: Sequence[float] | None = None,
    launch: Launch | None = None,
    command: str | None = None,
    hypotheses: Sequence[str] | None = None,
    data_sizes: Sequence[int] | None = None,
    tuned: str | Path | Sequence[str | Path] | None = None,
) -> dict[str, Any]:
    """Run (or finish) the study; returns ``{"rows", "summary", "files"}``.

    ``hypotheses`` (``A-B`` each) is the Holm family; by default :data:`HYPOTHESES` where present.
    ``label_fractions`` and ``data_sizes`` are the data axes (:func:`data_points`); the headline
    summary, ``study.png`` and the hypotheses are those of the full labels at the largest size.
    ``tuned`` (a ``convitac tune --out`` folder) gives each variant the tuned overrides of the
    space that fits it, as ``tables --tuned`` gives a row (its family from ``model.name``, then
    :func:`~convitac.experiments.tuned.match_space`); the variant's own overrides are applied
    again on top, since they define it.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parsed = dict(parse_variant(v) for v in variants)
    if len(parsed) != len(variants):
        raise UserError(f"variant names must be unique, got {list(variants)}")
    names = list(parsed)
    reference = reference or names[0]
    if reference not in parsed:
        raise UserError(f"reference {reference!r} is not one of the variants {names}")
    family = hypotheses_for(names, reference, hypotheses)
    points = data_points(cfg, label_fractions, data_sizes)
    spaces: list[dict[str, Any]] = []
    taken = Taken()  # (variant, task) -> the tuned space it took
    if tuned is not None:
        spaces = tuned_spaces(tuned)
    for name, over in parsed.items():
        bad = [k for k in over if k.split(".")[0] in ("data", "synthetic")]
        if bad:
            raise UserError(
                f"variant {name!r} changes the data ({', '.join(bad)}): every variant of a seed "
                "must see identical data; change data and synthetic keys for the whole study"
            )
    for name, over in parsed.items():  # every variant is checked before any trains
        check_variant(cfg, name, over)
    from convitac.engine.loop import git_sha

    started = (datetime.now().isoformat(timespec="seconds"), git_sha())  # the code that runs
    cells: list[tuple[int, Point, str, str]] = []  # (seed, data point, variant, cell key)
    jobs = []
    for seed in seeds:
        for point in points:
            for name in names:
                c = seed_config(cfg, seed)
                for key, value in parsed[name].items():
                    override(c, key, value)
                point.apply(c)
                if spaces:  # the variant's own overrides define it: applied again on top,
                    take_space(c, family_of(c.model.name), spaces, parsed[name], taken, name)
                    point.apply(c)  # and so do the study's data axes
                c.run.progress = False if not progress else c.run.progress
                js = jobs_for(validate(c), f"seed{seed}/{name}{point.suffix}")
                jobs += js
                cells.append((seed, point, name, js[-1].key))
    used = taken.used()  # variant -> the tuned space it took
    if tuned is not None and (warning := untuned_warning(tuned, used, "variants")):
        print(warning, file=sys.stderr)
    total = len({j.key for j in jobs})
    bar = progress_bar(total=total, desc="study", unit="job", disable=not progress)

    def tick(done: int, _: int) -> None:
        bar.n = done
        bar.refresh()

    store = execute(jobs, out, launch, tick)
    bar.close()
    rows = []
    at: dict[Point, list[dict[str, Any]]] = {p: [] for p in points}
    synthetic = cfg.data.dataset == "synthetic"
    for seed, point, name, key in cells:
        r = store.get(key)
        assert r is not None, key  # execute() raised if any job is missing
        row = {**r, "seed": seed, "variant": name, "label_fraction": point.fraction, "cell": key}
        if synthetic:  # the world each cell saw
            row["num_samples"] = point.samples or cfg.synthetic.num_samples
            row["num_objects"] = point.objects or cfg.synthetic.num_objects
        row["not_trained"] = int(not_trained(r.get("best_epoch"), r.get("epochs_run")))
        rows.append(row)
        at[point].append(row)
    _write_results(out / "results.csv", rows)
    summaries = {p: summarize(at[p], names, reference) for p in points}
    text = "".join(
        format_summary(summaries[p], at[p], reference, p.title or None, family) for p in points
    )
    if len(points) > 1:  # one table along the data axes first, the sections per point after
        text = format_axes(summaries, points, at) + text
    if tuned is not None:
        text += tuned_note(tuned, spaces, used, "Variants", borrowed=taken.borrowed())
    (out / "results.md").write_text(text)
    fractions = sorted({p.fraction for p in points}, reverse=True)
    sizes = sorted({p.samples for p in points if p.samples is not None}, reverse=True)
    _write_meta(
        out, cfg, parsed, seeds, fractions, reference, command, store.damaged(), started, family,
        sizes, {"from": _tuned_from(tuned), "variants": used} if tuned is not None else None,
    )  # fmt: skip
    full = at[points[0]]
    files = {"csv": out / "results.csv", "md": out / "results.md", "json": out / "study.json"}
    files["png"] = plot_study(full, names, out / "study.png")
    top = points[0].samples
    if len(fractions) > 1:  # at the largest size
        these = [r for p in points if p.samples == top for r in at[p]]
        files["label_efficiency"] = plot_label_efficiency(
            these, names, out / "label_efficiency.png"
        )
    if len(sizes) > 1:  # with every label
        these = [r for p in points if p.fraction == fractions[0] for r in at[p]]
        files["data_scaling"] = plot_data_scaling(these, names, out / "data_scaling.png")
    return {
        "rows": rows,
        "summary": summaries[points[0]],
        "hypotheses": hypothesis_tests(full, family),
        "summaries": summaries,
        "files": files,
    }


def format_axes(
    summaries: Mapping[Point, Mapping[str, Any]],
    points: Sequence[Point],
    at: Mapping[Point, Sequence[Mapping[str, Any]]],
) -> str:
    """The study along its data axes: per variant and point, test accuracy (mean ± std over
    seeds), with the cells that did not train counted; the point's mean training samples in the
    header where the cells recorded them."""
    variants = list(dict.fromkeys(v for p in points for v in summaries[p]))
    heads = []
    for p in points:
        label = " ".join(
            ([f"n={p.samples}"] if p.samples is not None else [])
            + ([f"{100 * p.fraction:g}% labels"] if p.fraction < 1 or p.samples is None else [])
        )
        seen = [r.get("train_samples") for r in at[p]]
        counts = [float(x) for x in seen if x not in (None, "")]
        if counts and len(counts) == len(seen):
            label += f" ({sum(counts) / len(counts):.0f} train)"
        heads.append(label)
    lines = [
        "# Along the data axes: test accuracy, mean ± std over seeds († n: cells not trained)",
        "",
        "| variant | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(points),
    ]
    for v in variants:
        cells = []
        for p in points:
            e = summaries[p].get(v)
            if e is None:
                cells.append("-")
                continue
            m, sd = e["test_accuracy"]
            cell = f"{m:.3f} ± {_num(sd, '.3f')}"
            cells.append(cell + (f" † {e['not_trained']}" if e["not_trained"] else ""))
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n"


def _tuned_from(tuned: str | Path | Sequence[str | Path]) -> str | list[str]:
    """``study.json``'s record of ``--tuned``: the folder, or the folders when several."""
    many = folders_of(tuned)
    return str(many[0]) if len(many) == 1 else [str(t) for t in many]


def _write_meta(
    out: Path,
    cfg: Config,
    variants: dict[str, dict[str, Any]],
    seeds: Sequence[int],
    fractions: Sequence[float],
    reference: str,
    command: str | None,
    damaged: dict[str, str],
    started: tuple[str, str],
    family: Sequence[tuple[str, str]] = (),
    sizes: Sequence[int] = (),
    tuned: dict[str, Any] | None = None,
) -> None:
    """``study.json``: what was run, by which command and code, when (and, with ``--tuned DIR``,
    the space each variant took); its paths relative to the project, as a user there would type
    them (:mod:`~convitac.experiments.paths`)."""
    import torch

    from convitac.experiments.paths import relative_command, relative_text, relative_values
    from convitac.version import __version__

    meta = {
        "command": relative_command(command),
        "started": started[0],
        "finished": datetime.now().isoformat(timespec="seconds"),
        "version": __version__,
        "git_sha": started[1],
        "torch": torch.__version__,
        "variants": variants,
        "seeds": list(seeds),
        "label_fractions": list(fractions),
        "data_sizes": list(sizes),
        "tuned": relative_values(tuned),
        "reference": reference,
        "hypotheses": [f"{a} - {b}" for a, b in family],
        "config": relative_values(cfg.to_dict()),
        "damaged_cells": {k: relative_text(v) for k, v in damaged.items()},
    }
    (out / "study.json").write_text(json.dumps(meta, indent=2, default=str))


def summarize(
    rows: Sequence[Mapping[str, Any]], variants: Sequence[str], reference: str
) -> dict[str, Any]:
    """Per variant: mean/std of val and test metrics, the best epoch and epochs run, how many
    cells did not train, and the paired difference to ``reference`` on test and val (raw p,
    descriptive: the study's tests are its hypotheses, :func:`hypothesis_tests`)."""
    by = {(int(r["seed"]), r["variant"]): r for r in rows}
    seeds = sorted({int(r["seed"]) for r in rows})
    out: dict[str, Any] = {}
    for v in variants:
        mine = [by[s, v] for s in seeds if (s, v) in by]
        if not mine:
            continue
        entry: dict[str, Any] = {"k": len(mine)}
        for metric in (
            "val_accuracy", "test_accuracy", "test_macro_f1", "wall_s", "epochs_run", "best_epoch",
        ):  # fmt: skip
            vals = [float(r[metric]) for r in mine if r.get(metric) not in (None, "")]
            entry[metric] = mean_std(vals) if vals else (math.nan, math.nan)
        entry["not_trained"] = sum(
            not_trained(r.get("best_epoch"), r.get("epochs_run")) for r in mine
        )
        entry["params_mib"] = float(mine[0]["params_mib"])
        pair = [s for s in seeds if (s, v) in by and (s, reference) in by]
        if v != reference and pair:
            entry["vs_reference"] = {
                m: paired(
                    [float(by[s, v][m]) for s in pair], [float(by[s, reference][m]) for s in pair]
                )
                for m in ("test_accuracy", "val_accuracy")
            }
        out[v] = entry
    return out


def hypothesis_tests(
    rows: Sequence[Mapping[str, Any]], hypotheses: Sequence[tuple[str, str]]
) -> list[dict[str, Any]]:
    """The Holm family of the study: each hypothesis ``a - b`` paired over the seeds both have, on
    test (and val, descriptive), Holm-adjusted over the hypotheses that have a paired seed; each
    with the smallest |t| that could pass at its K and the family's m."""
    by = {(int(r["seed"]), r["variant"]): r for r in rows}
    seeds = sorted({int(r["seed"]) for r in rows})
    found: list[dict[str, Any]] = []
    for a, b in hypotheses:
        both = [s for s in seeds if (s, a) in by and (s, b) in by]
        if not both:
            continue
        d = {
            m: paired([float(by[s, a][m]) for s in both], [float(by[s, b][m]) for s in both])
            for m in ("test_accuracy", "val_accuracy")
        }
        found.append({"a": a, "b": b, "test": d["test_accuracy"], "val": d["val_accuracy"]})
    adjusted = holm([h["test"].p for h in found])
    m = len([h for h in found if not math.isnan(h["test"].p)])
    order = sorted((h["test"].p, i) for i, h in enumerate(found) if not math.isnan(h["test"].p))
    step = {i: r + 1 for r, (_, i) in enumerate(order)}  # Holm's step: the rank of its p
    for i, (h, p) in enumerate(zip(found, adjusted, strict=True)):
        t = h["test"]
        h["holm"] = p
        h["t"] = t.mean / (t.std / math.sqrt(t.k)) if t.k > 1 and t.std > 0 else math.nan
        h["t_needed"] = holm_threshold(t.k, m)  # the first step's bar
        h["step"] = step.get(i)
        h["t_step"] = holm_threshold(t.k, m, step=step[i]) if i in step else math.inf
        h["m"] = m
    return found


def _p(p: float) -> str:
    return "-" if math.isnan(p) else f"{p:.3f}" if p >= 0.001 else "<0.001"


def _ci(d: Any) -> str:
    """A paired difference's 95% interval; ``-`` with one seed, where there is none."""
    if math.isnan(d.low) or math.isnan(d.high):
        return "-"
    return f"[{d.low:+.3f}, {d.high:+.3f}]"


def _num(x: float, fmt: str = ".2f") -> str:
    return "-" if math.isnan(x) or math.isinf(x) else format(x, fmt)


def format_summary(
    summary: Mapping[str, Any],
    rows: Sequence[Mapping[str, Any]],
    reference: str,
    point: str | None = None,
    hypotheses: Sequence[tuple[str, str]] | None = None,
) -> str:
    """The Markdown of one data point (``point``: its title, e.g. ``Point.title``)."""
    seeds = sorted({int(r["seed"]) for r in rows})
    title = f" ({point})" if point else ""
    family = (
        list(hypotheses) if hypotheses is not None else hypotheses_for(list(summary), reference)
    )
    untrained = [r for r in rows if not_trained(r.get("best_epoch"), r.get("epochs_run"))]
    lines = [
        f"# Study: {len(summary)} variants x {len(seeds)} seeds ({', '.join(map(str, seeds))}){title}",
        "",
        "Selected on val (best.ckpt), tested once. Mean ± std over seeds.",
        "",
    ]
    if untrained:
        lines += [
            f"**{len(untrained)} of {len(rows)} cells did not train** (best val epoch in the first "
            "10% of the epochs run; marked † below). They are in the means and the comparisons, "
            "which are not evidence where they rest on them.",
            "",
        ]
    lines += stage1_warning(stage1_untrained(rows))
    lines += stage1_alignment(rows)
    lines += [
        "| variant | K | val acc | test acc | test macro-F1 | best epoch (1-based) | epochs run | not trained | params MiB | train s/cell |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v, e in summary.items():
        lines.append(
            f"| {v} | {e['k']} | {e['val_accuracy'][0]:.3f} ± {e['val_accuracy'][1]:.3f} | "
            f"{e['test_accuracy'][0]:.3f} ± {e['test_accuracy'][1]:.3f} | "
            f"{e['test_macro_f1'][0]:.3f} ± {e['test_macro_f1'][1]:.3f} | "
            f"{_num(e['best_epoch'][0] + 1, '.1f')} | {e['epochs_run'][0]:.1f} | "
            f"{e['not_trained']}/{e['k']} | {e['params_mib']:.2f} | {e['wall_s'][0]:.0f} |"
        )
    found = hypothesis_tests(rows, family)
    if found:
        k = max(h["test"].k for h in found)
        lines += [
            "",
            f"Hypotheses (the Holm family, m = {found[0]['m']}): per-seed difference a - b on test, "
            "95% t interval over seeds, W/T/L, two-sided paired t test, Holm-adjusted over these "
            f"hypotheses only. At K = {k} and m = {found[0]['m']}, Holm's first step at 0.05 needs "
            f"|t| > {_num(holm_threshold(k, found[0]['m']))}: a hypothesis above that passes "
            "whatever the others do. The r-th smallest p is compared with 0.05 / (m - r + 1), and "
            "only once every smaller one has passed, so a later step's bar is lower (column *abs t at its "
            "step*; the last step's is "
            f"{_num(holm_threshold(k, found[0]['m'], step=found[0]['m']))}).",
            "",
            "| hypothesis | K | test acc diff | 95% CI | W/T/L | t | Holm step | abs t at its step | p | p (Holm) | val acc diff | val W/T/L |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for h in found:
            t, va = h["test"], h["val"]
            step = f"{h['step']} of {h['m']}" if h["step"] else "-"  # no step: one seed, no test
            lines.append(
                f"| {h['a']} - {h['b']} | {t.k} | {t.mean:+.3f} | {_ci(t)} | {t.wtl} | "
                f"{_num(h['t'])} | {step} | {_num(h['t_step'])} | "
                f"{_p(t.p)} | {_p(h['holm'])} | "
                f"{va.mean:+.3f} | {va.wtl} |"
            )
    lines += [
        "",
        f"Paired against `{reference}` (per-seed difference, variant - {reference}; 95% t interval "
        "over seeds; W/T/L = seeds where the variant is ahead / level / behind; p: two-sided paired "
        "t test, not corrected: the claims are the hypotheses above):",
        "",
        "| variant | K | test acc diff | 95% CI | W/T/L | p | val acc diff | val 95% CI | val W/T/L |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v, e in summary.items():
        if "vs_reference" not in e:
            continue
        t, va = e["vs_reference"]["test_accuracy"], e["vs_reference"]["val_accuracy"]
        lines.append(
            f"| {v} | {t.k} | {t.mean:+.3f} | {_ci(t)} | {t.wtl} | {_p(t.p)} | "
            f"{va.mean:+.3f} | {_ci(va)} | {va.wtl} |"
        )
    variants = list(summary)
    by = {(int(r["seed"]), r["variant"]): r for r in rows}
    if len(variants) > 2:
        lines += [
            "",
            "Every pair (row - column), test accuracy: mean difference [95% t interval] W/T/L "
            "(descriptive, no test):",
            "",
            "| row - column | " + " | ".join(variants[:-1]) + " |",
            "|---|" + "---|" * (len(variants) - 1),
        ]
        for i, a in enumerate(variants[1:], 1):
            cells = []
            for b in variants[:-1]:
                pair = [s for s in seeds if (s, a) in by and (s, b) in by]
                if variants.index(b) >= i or not pair:
                    cells.append("")
                    continue
                d = paired(
                    [float(by[s, a]["test_accuracy"]) for s in pair],
                    [float(by[s, b]["test_accuracy"]) for s in pair],
                )
                cells.append(f"{d.mean:+.3f} {_ci(d)} {d.wtl}")
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines += _modality_lines(summary, rows, "val") + _modality_lines(summary, rows, "test")
    lines += ["", "Per seed, test accuracy (best epoch / epochs run; † not trained):", ""]
    lines.append("| seed | " + " | ".join(variants) + " |")
    lines.append("|---|" + "---|" * len(variants))
    for s in seeds:
        cells = [_seed_cell(by[s, v]) if (s, v) in by else "-" for v in variants]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n"


RELIANCE = {
    "touch_swapped_accuracy": "touch from another sample",
    "vision_swapped_accuracy": "vision from another sample",
    "touch_mean_accuracy": "touch: its mean frame",
    "vision_mean_accuracy": "vision: its mean frame",
}


def _modality_lines(
    summary: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], split: str = "test"
) -> list[str]:
    """Modality use on ``split``: mean accuracy with each modality changed, and the change (val's
    is what a remedy is chosen on; test's is reported)."""
    pre = "val_" if split == "val" else ""
    have = [r for r in rows if r.get(f"{pre}touch_swapped_accuracy") not in (None, "")]
    if not have:
        return []
    lines = [
        "",
        f"Modality use ({split}, mean over seeds: accuracy with one modality's frames taken from "
        f"another {split} sample, a seeded derangement, or replaced by the split's mean frame; in "
        "brackets the change from the true pairs):",
        "",
        f"| variant | {split} acc | " + " | ".join(RELIANCE.values()) + " |",
        "|---|---|" + "---|" * len(RELIANCE),
    ]
    for v in summary:
        mine = [r for r in have if r["variant"] == v]
        if not mine:
            continue
        true = sum(float(r[f"{split}_accuracy"]) for r in mine) / len(mine)
        cells = []
        for key in RELIANCE:
            x = sum(float(r[pre + key]) for r in mine) / len(mine)
            cells.append(f"{x:.3f} ({x - true:+.3f})")
        lines.append(f"| {v} | {true:.3f} | " + " | ".join(cells) + " |")
    return lines


def _seed_cell(r: Mapping[str, Any]) -> str:
    text = f"{float(r['test_accuracy']):.3f}"
    if r.get("best_epoch") not in (None, "") and r.get("epochs_run") not in (None, ""):
        text += f" ({int(float(r['best_epoch'])) + 1}/{int(float(r['epochs_run']))})"
    return text + (" †" if not_trained(r.get("best_epoch"), r.get("epochs_run")) else "")


def plot_study(rows: Sequence[Mapping[str, Any]], variants: Sequence[str], path: Path) -> Path:
    """Test accuracy per variant, one line per seed joining its points, the mean in black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(int(r["seed"]), r["variant"]): float(r["test_accuracy"]) for r in rows}
    seeds = sorted({s for s, _ in by})
    use = [r for r in rows if r.get("touch_swapped_accuracy") not in (None, "")]
    width = 1.6 + 1.3 * len(variants)
    fig, axes = plt.subplots(
        1, 2 if use else 1, figsize=(2 * width if use else width, 3.6), dpi=110, squeeze=False
    )
    ax = axes[0][0]
    x = list(range(len(variants)))
    for s in seeds:
        xs = [i for i, v in enumerate(variants) if (s, v) in by]
        ax.plot(xs, [by[s, variants[i]] for i in xs], "o-", alpha=0.6, lw=1.2, label=f"seed {s}")
    means = []
    for v in variants:
        vals = [by[s, v] for s in seeds if (s, v) in by]
        means.append(sum(vals) / len(vals) if vals else float("nan"))
    ax.plot(x, means, "k_", ms=28, mew=2.5, label="mean")
    bad = [
        (variants.index(r["variant"]), float(r["test_accuracy"]))
        for r in rows
        if r["variant"] in variants and not_trained(r.get("best_epoch"), r.get("epochs_run"))
    ]
    if bad:  # a cell that did not train is marked, not left to read as a result
        ax.plot(*zip(*bad, strict=True), "x", color="red", ms=10, mew=2, label="not trained")
    ax.set_xticks(x, variants)
    ax.set_ylabel("test accuracy (best.ckpt on val)")
    ax.set_title(f"{len(seeds)} seeds: a line joins one seed's variants")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    if use:  # modality use: what swapping each stream costs, per seed and on average
        ax2 = axes[0][1]
        for j, (key, colour) in enumerate(
            (("touch_swapped_accuracy", "tab:orange"), ("vision_swapped_accuracy", "tab:blue"))
        ):
            lost: dict[int, list[float]] = {}
            for r in use:
                if r["variant"] in variants:
                    d = float(r["test_accuracy"]) - float(r[key])
                    lost.setdefault(variants.index(r["variant"]), []).append(d)
            label = "touch" if key.startswith("touch") else "vision"
            shift = (j - 0.5) * 0.25
            px = [float(i) + shift for i, ds in lost.items() for _ in ds]
            py = [d for ds in lost.values() for d in ds]
            ax2.plot(px, py, "o", color=colour, alpha=0.6, label=f"{label} from another sample")
            for i, ds in lost.items():
                ax2.plot([i + shift], [sum(ds) / len(ds)], "_", color="k", ms=14, mew=2)
        ax2.axhline(0, color="k", lw=0.6)
        ax2.set_xticks(x, variants)
        ax2.set_ylabel("test accuracy lost")
        ax2.set_title("modality use: accuracy lost when a stream is swapped", fontsize=9)
        ax2.grid(axis="y", alpha=0.3)
        ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_label_efficiency(
    rows: Sequence[Mapping[str, Any]], variants: Sequence[str], path: Path
) -> Path:
    """Test accuracy against the labelled share of training objects, per variant: the mean over
    seeds with its 95% t interval."""
    fractions = sorted({float(r["label_fraction"]) for r in rows})
    return _plot_axis(
        rows, variants, path, "label_fraction", {f: f for f in fractions},
        {f: f"{100 * f:g}%" for f in fractions},
        "labelled share of the training objects (Stage 2)", "label efficiency",
    )  # fmt: skip


def plot_data_scaling(
    rows: Sequence[Mapping[str, Any]], variants: Sequence[str], path: Path
) -> Path:
    """Test accuracy against the training samples, per variant (one point per world size, placed
    at its mean training-split size over the seeds): the mean over seeds, 95% t interval."""
    sizes = sorted({int(float(r["num_samples"])) for r in rows})
    where: dict[float, float] = {}
    ticks: dict[float, str] = {}
    for n in sizes:
        seen = [r.get("train_samples") for r in rows if int(float(r["num_samples"])) == n]
        counts = [float(x) for x in seen if x not in (None, "")]
        where[n] = sum(counts) / len(counts) if len(counts) == len(seen) else float(n)
        ticks[n] = f"{where[n]:.0f}" if len(counts) == len(seen) else f"world {n}"
    return _plot_axis(
        rows, variants, path, "num_samples", where, ticks,
        "training samples (the world's size scaled, objects alike)", "data scaling",
    )  # fmt: skip


def _plot_axis(
    rows: Sequence[Mapping[str, Any]],
    variants: Sequence[str],
    path: Path,
    key: str,
    where: Mapping[float, float],
    ticks: Mapping[float, str],
    xlabel: str,
    name: str,
) -> Path:
    """Test accuracy along one data axis: each row's ``key`` picks its point, drawn at
    ``where[point]`` (log scale); cells that did not train are crossed and counted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from convitac.experiments.stats import t_quantile_975

    fig, ax = plt.subplots(figsize=(5.4, 3.8), dpi=110)
    for v in variants:
        xs, ys, lo, hi = [], [], [], []
        marks = []
        dots: list[tuple[float, list[float]]] = []
        for point, x in where.items():
            cells = [r for r in rows if r["variant"] == v and float(r[key]) == point]
            vals = [float(r["test_accuracy"]) for r in cells]
            if not vals:
                continue
            bad = sum(not_trained(r.get("best_epoch"), r.get("epochs_run")) for r in cells)
            if bad:  # the mean rests on cells that did not train: say how many
                marks.append((x, bad, len(cells)))
            m, s = mean_std(vals)
            half = t_quantile_975(len(vals) - 1) * s / math.sqrt(len(vals)) if len(vals) > 1 else 0
            xs.append(x)
            ys.append(m)
            lo.append(max(m - half, 0.0))  # an accuracy's interval stops at its bounds
            hi.append(min(m + half, 1.0))
            dots.append((x, vals))
        (line,) = ax.plot(xs, ys, "o-", label=v)
        ax.fill_between(xs, lo, hi, alpha=0.15, color=line.get_color())
        for x, vals in dots:  # each seed's cell: a mean of 3 can hide a bimodal row
            ax.plot([x] * len(vals), vals, ".", color=line.get_color(), alpha=0.5, ms=5)
        for x, bad, n in marks:
            y = ys[xs.index(x)]
            ax.plot([x], [y], "x", color="red", ms=9, mew=2)
            ax.annotate(f"{bad}/{n} not trained", (x, y), fontsize=6, color=line.get_color(),
                        xytext=(4, -10), textcoords="offset points")  # fmt: skip
    chance = {float(r["test_chance"]) for r in rows if r.get("test_chance") not in (None, "")}
    if len(chance) == 1:  # one task: its chance level is the floor to read against
        ax.axhline(chance.pop(), color="grey", ls="--", lw=0.8, label="chance")
    ax.set_ylim(0.0, 1.02)
    ax.set_xscale("log")
    ax.set_xticks(list(where.values()), [ticks[p] for p in where])
    ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel("test accuracy (val-selected)")
    k = len({int(r["seed"]) for r in rows})
    ax.set_title(f"{name}: mean over {k} seeds, 95% t interval", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
