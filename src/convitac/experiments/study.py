"""``convitac study``: variants x seeds, selected on val, tested once, compared in pairs.

For each seed the world, its object split and every initialisation change with the seed
(``synthetic.seed``, ``data.split_seed`` and ``run.seed`` are all set to it). Within a seed every
variant sees the identical data, schedule and initial weights of its shared parts; Stage 1 is
pretrained once per distinct ``contrastive`` setting and shared by the variants that use it. Each
cell's ``best.ckpt`` is chosen on val and the test split is scored once, on it.

Outputs in ``out``: ``results.csv`` (one row per cell), ``results.md`` (per variant mean ± std;
per variant against the reference, the paired difference with its 95% t interval and wins/K),
``study.png`` (test accuracy per variant, one line per seed) and ``runs/`` (every run directory).
A rerun with the same ``out`` skips the cells already in ``results.csv``.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from convitac.config import Config, override, validate
from convitac.errors import UserError
from convitac.experiments.stats import mean_std, paired

# name -> dotted overrides. The first four are the evidence issue's controls; the rest re-decide
# the design notes of the README on val.
VARIANTS: dict[str, dict[str, Any]] = {
    "no_cec": {"model.conditioning": "none"},
    "learned": {"model.conditioning": "both", "model.conditioning_source": "learned"},
    "random_frozen": {"model.conditioning": "both", "model.conditioning_source": "random_frozen"},
    "cec": {"model.conditioning": "both", "model.conditioning_source": "stage1"},
    "cec_residual": {"model.conditioning": "both", "model.cec_residual": True},
    "cec_per_modality_proj": {"model.conditioning": "both", "model.cec_shared_proj": False},
    "cec_stage1_aug": {"model.conditioning": "both", "contrastive.augment": True},
}

COLUMNS = [
    "seed",
    "variant",
    "val_accuracy",
    "val_macro_f1",
    "test_accuracy",
    "test_macro_f1",
    "test_chance",
    "best_epoch",
    "epochs",
    "params_mib",
    "trainable_mib",
    "wall_s",
    "stage1_s",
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


def needs_stage1(cfg: Config) -> bool:
    from convitac.models.baselines import base_name

    return (
        base_name(cfg.model.name) is None
        and cfg.model.conditioning != "none"
        and cfg.model.conditioning_source == "stage1"
    )


def stage1_encoder(
    cfg: Config, splits: dict[str, Any], seed: int, done: dict[str, tuple[Path, float]]
) -> tuple[Path, float]:
    """The Stage-1 encoder for ``cfg``'s contrastive setting and seed, and the seconds it took.

    Run once per setting (``done`` remembers them within a call) into ``seed{N}/stage1-KEY``; a
    finished one on disk (a resumed study or table) is reused. Shared by the study and tables.
    """
    from convitac.engine.pretrain import pretrain

    key = _stage1_key(cfg)
    if key not in done:
        p = copy.deepcopy(cfg)
        p.run.name = f"seed{seed}/stage1-{key}"
        file = Path(p.run.out_dir) / p.run.name / "contrastive_encoder.safetensors"
        t0 = time.perf_counter()
        if not file.is_file():
            file = pretrain(p, splits)["encoder"]
        done[key] = (file, time.perf_counter() - t0)
    return done[key]


def _stage1_key(cfg: Config) -> str:
    blob = json.dumps(
        {
            "contrastive": cfg.contrastive.__dict__,
            "seed": cfg.run.seed,
            "precision": cfg.run.precision,
        },
        sort_keys=True,
    )
    return hashlib.sha1(blob.encode()).hexdigest()[:8]


def read_results(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["seed"] = int(r["seed"])
        for k in COLUMNS[2:]:
            if r.get(k) not in (None, ""):
                r[k] = float(r[k])
    return rows


def _write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(sorted(rows, key=lambda r: (r["seed"], str(r["variant"]))))
    tmp.replace(path)


def run_study(
    cfg: Config,
    variants: Sequence[str],
    seeds: Sequence[int],
    out: str | Path,
    reference: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or finish) the study; returns ``{"rows", "summary", "files"}``."""
    from convitac.data import create_dataset
    from convitac.engine.train import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parsed = dict(parse_variant(v) for v in variants)
    if len(parsed) != len(variants):
        raise UserError(f"variant names must be unique, got {list(variants)}")
    names = list(parsed)
    reference = reference or names[0]
    if reference not in parsed:
        raise UserError(f"reference {reference!r} is not one of the variants {names}")
    for name, over in parsed.items():
        bad = [k for k in over if k.split(".")[0] in ("data", "synthetic")]
        if bad:
            raise UserError(
                f"variant {name!r} changes the data ({', '.join(bad)}): every variant of a seed "
                "must see identical data; change data and synthetic keys for the whole study"
            )
    for name, over in parsed.items():  # every variant is checked before any trains
        check_variant(cfg, name, over)
    results_file = out / "results.csv"
    rows = read_results(results_file)
    done = {(r["seed"], r["variant"]) for r in rows}
    todo = [(s, v) for s in seeds for v in names if (s, v) not in done]
    (out / "study.json").write_text(
        json.dumps(
            {
                "variants": parsed,
                "seeds": list(seeds),
                "reference": reference,
                "config": cfg.to_dict(),
            },
            indent=2,
            default=str,
        )
    )
    bar = tqdm(
        total=len(seeds) * len(names),
        initial=len(seeds) * len(names) - len(todo),
        desc="study",
        unit="cell",
        disable=not progress,
    )
    for seed in seeds:
        cells = [v for s, v in todo if s == seed]
        if not cells:
            continue
        base = copy.deepcopy(cfg)
        override(base, "synthetic.seed", seed)
        override(base, "data.split_seed", seed)
        override(base, "run.seed", seed)
        base.run.out_dir = str(out / "runs")
        base.run.resume = None
        base.run.overwrite = True  # a cell interrupted earlier is rerun from the start
        splits = create_dataset(base)
        encoders: dict[str, tuple[Path, float]] = {}
        for name in cells:
            c = copy.deepcopy(base)
            for key, value in parsed[name].items():
                override(c, key, value)
            encoder: Path | None = None
            stage1_s = 0.0
            if needs_stage1(c):
                encoder, stage1_s = stage1_encoder(c, splits, seed, encoders)
            c.run.name = f"seed{seed}/{name}"
            bar.set_postfix_str(f"seed {seed} {name}")
            t0 = time.perf_counter()
            res = train(c, encoder, splits)
            wall = time.perf_counter() - t0
            model_params = res["params_mib"]
            rows.append(
                {
                    "seed": seed,
                    "variant": name,
                    "val_accuracy": res["val"]["accuracy"] if res["val"] else float("nan"),
                    "val_macro_f1": res["val"]["macro_f1"] if res["val"] else float("nan"),
                    "test_accuracy": res["test"]["accuracy"],
                    "test_macro_f1": res["test"]["macro_f1"],
                    "test_chance": res["test"]["chance"],
                    "best_epoch": res["best_epoch"],
                    "epochs": c.train.epochs,
                    "params_mib": model_params,
                    "trainable_mib": res["trainable_mib"],
                    "wall_s": wall,
                    "stage1_s": stage1_s,
                }
            )
            _write_results(results_file, rows)
            bar.update()
    bar.close()
    rows = read_results(results_file)
    rows = [r for r in rows if r["variant"] in parsed and r["seed"] in set(seeds)]
    summary = summarize(rows, names, reference)
    (out / "results.md").write_text(format_summary(summary, rows, reference))
    files = {"csv": results_file, "md": out / "results.md"}
    files["png"] = plot_study(rows, names, out / "study.png")
    return {"rows": rows, "summary": summary, "files": files}


def summarize(
    rows: Sequence[Mapping[str, Any]], variants: Sequence[str], reference: str
) -> dict[str, Any]:
    """Per variant: mean/std of val and test metrics; paired test difference to ``reference``."""
    by = {(int(r["seed"]), r["variant"]): r for r in rows}
    seeds = sorted({int(r["seed"]) for r in rows})
    out: dict[str, Any] = {}
    for v in variants:
        mine = [by[s, v] for s in seeds if (s, v) in by]
        if not mine:
            continue
        entry: dict[str, Any] = {"k": len(mine)}
        for metric in ("val_accuracy", "test_accuracy", "test_macro_f1", "wall_s"):
            entry[metric] = mean_std([float(r[metric]) for r in mine])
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


def format_summary(
    summary: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], reference: str
) -> str:
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = [
        f"# Study: {len(summary)} variants x {len(seeds)} seeds ({', '.join(map(str, seeds))})",
        "",
        "Selected on val (best.ckpt), tested once. Mean ± std over seeds.",
        "",
        "| variant | K | val acc | test acc | test macro-F1 | params MiB | train s/cell |",
        "|---|---|---|---|---|---|---|",
    ]
    for v, e in summary.items():
        lines.append(
            f"| {v} | {e['k']} | {e['val_accuracy'][0]:.3f} ± {e['val_accuracy'][1]:.3f} | "
            f"{e['test_accuracy'][0]:.3f} ± {e['test_accuracy'][1]:.3f} | "
            f"{e['test_macro_f1'][0]:.3f} ± {e['test_macro_f1'][1]:.3f} | {e['params_mib']:.2f} | "
            f"{e['wall_s'][0]:.0f} |"
        )
    lines += [
        "",
        f"Paired against `{reference}` (per-seed difference, variant - {reference}; 95% t interval "
        "over seeds; wins = seeds where the variant is ahead):",
        "",
        "| variant | K | test acc diff | 95% CI | wins/K | val acc diff | val 95% CI |",
        "|---|---|---|---|---|---|---|",
    ]
    for v, e in summary.items():
        if "vs_reference" not in e:
            continue
        t, va = e["vs_reference"]["test_accuracy"], e["vs_reference"]["val_accuracy"]
        lines.append(
            f"| {v} | {t.k} | {t.mean:+.3f} | [{t.low:+.3f}, {t.high:+.3f}] | {t.wins}/{t.k} | "
            f"{va.mean:+.3f} | [{va.low:+.3f}, {va.high:+.3f}] |"
        )
    variants = list(summary)
    by = {(int(r["seed"]), r["variant"]): r for r in rows}
    if len(variants) > 2:
        lines += [
            "",
            "Every pair (row - column), test accuracy: mean difference [95% t interval] wins/K:",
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
                cells.append(f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}] {d.wins}/{d.k}")
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines += ["", "Per seed, test accuracy:", ""]
    lines.append("| seed | " + " | ".join(variants) + " |")
    lines.append("|---|" + "---|" * len(variants))
    for s in seeds:
        cells = [
            f"{float(by[s, v]['test_accuracy']):.3f}" if (s, v) in by else "-" for v in variants
        ]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_study(rows: Sequence[Mapping[str, Any]], variants: Sequence[str], path: Path) -> Path:
    """Test accuracy per variant, one line per seed joining its points, the mean in black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(int(r["seed"]), r["variant"]): float(r["test_accuracy"]) for r in rows}
    seeds = sorted({s for s, _ in by})
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(variants), 3.6), dpi=110)
    x = list(range(len(variants)))
    for s in seeds:
        xs = [i for i, v in enumerate(variants) if (s, v) in by]
        ax.plot(xs, [by[s, variants[i]] for i in xs], "o-", alpha=0.6, lw=1.2, label=f"seed {s}")
    means = []
    for v in variants:
        vals = [by[s, v] for s in seeds if (s, v) in by]
        means.append(sum(vals) / len(vals) if vals else float("nan"))
    ax.plot(x, means, "k_", ms=28, mew=2.5, label="mean")
    ax.set_xticks(x, variants)
    ax.set_ylabel("test accuracy (best.ckpt on val)")
    ax.set_title(f"{len(seeds)} seeds: a line joins one seed's variants")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
