"""The shared-information axis across studies: one ``convitac study`` per ``synthetic.shared``
level, read together.

Each level is its own study (its own world, so its own ``--out``); this module lines them up by
the bits of a material both modalities carry (:func:`~convitac.data.worlds.materials.shared_bits`)
and decides the declared hypotheses (by default ``cec - no_cec``, ``cec - random_frozen`` and
``cec - learned``) at every level and labelled share as **one** Holm family: a gain claimed at
one level has paid for being looked for at all of them. Beside the gains it reports what Stage 1
captured of each level's ceiling (the encoders the ``cec`` variants condition on), since a level
whose Stage 1 did not align cannot show what CEC does with an alignment.

The studies must differ in ``synthetic.shared`` only: their resolved configurations equal but for
the options that only place or pace a run (and the per-seed ones a study sets itself), the same
variants defined the same way, the same labelled shares, tuned spaces and hypotheses, and one
world size each. Otherwise the levels would differ in more than the axis. A comparison the
studies cannot make (a variant or share missing at a level) is listed, not dropped, and counts in
no family.

Outputs in ``out``: ``axis.csv`` (one row per level, labelled share and hypothesis), ``axis.md``
(the tables) and ``axis.png`` (the gains against shared bits, one panel per labelled share, each
seed drawn; the last panel Stage 1's captured share per level).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from convitac.errors import UserError
from convitac.experiments.stats import holm, mean_std, paired, stage1_scores

# Options that place or pace a run, or that the study sets per seed: not part of what a level is.
IGNORED = {
    "synthetic.shared", "synthetic.cache", "synthetic.workers", "synthetic.seed",
    "data.num_workers", "data.split_seed", "data.cache",
    "run.out_dir", "run.name", "run.progress", "run.threads", "run.resume", "run.overwrite",
    "run.log_every", "run.ckpt_every", "run.accelerator", "run.devices", "run.seed",
}  # fmt: skip
AXIS_COLUMNS = [
    "level", "shared_bits", "label_fraction", "hypothesis", "seeds", "mean", "low", "high",
    "wins", "ties", "losses", "p", "holm_p", "missing",
]  # fmt: skip


def _flat(cfg: Mapping[str, Any]) -> dict[str, Any]:
    return {
        f"{s}.{k}": v for s, sec in cfg.items() if isinstance(sec, dict) for k, v in sec.items()
    }


def read_level(study: str | Path) -> dict[str, Any]:
    """One study of the axis: ``{"dir", "level", "bits", "config", "variants", "meta", "rows"}``
    (``variants``: name -> its overrides, as the study recorded them)."""
    from convitac.data.worlds.materials import shared_bits
    from convitac.experiments.study import read_results

    study = Path(study)
    meta_path, rows_path = study / "study.json", study / "results.csv"
    for p in (meta_path, rows_path):
        if not p.is_file():
            raise UserError(f"{p}: not found; expected a finished `convitac study --out {study}`")
    try:
        meta = json.loads(meta_path.read_text())
        cfg = meta["config"]
        synthetic = cfg["synthetic"]
        dataset = cfg["data"]["dataset"]
        variants = dict(meta["variants"])
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{meta_path}: not a study's record ({e})") from None
    if dataset != "synthetic":
        raise UserError(
            f"{study}: data.dataset is {dataset!r}; the shared-information axis is a synthetic "
            "world's (synthetic.shared)"
        )
    if len(meta.get("data_sizes") or []) > 1:
        raise UserError(
            f"{meta_path}: a data-scaling study (--data-sizes {meta['data_sizes']}); the axis "
            "reads one world size per level: run each level at one size"
        )
    level = synthetic.get("shared", "block")
    rows = read_results(rows_path)
    if not rows:
        raise UserError(f"{rows_path}: no cells")
    return {
        "dir": study,
        "level": level,
        "bits": shared_bits(int(synthetic["num_materials"]), level),
        "config": cfg,
        "variants": variants,
        "meta": meta,
        "rows": rows,
    }


def check_levels(levels: Sequence[Mapping[str, Any]]) -> None:
    """The studies differ in ``synthetic.shared`` only, once per level (a :class:`UserError`
    naming both folders and the first difference otherwise)."""
    if len(levels) < 2:
        raise UserError(f"the axis needs at least two levels' studies, got {len(levels)}")
    seen: dict[str, Path] = {}
    for lv in levels:
        if lv["level"] in seen:
            raise UserError(
                f"level {lv['level']!r} twice: {seen[lv['level']]} and {lv['dir']} (one study "
                "per synthetic.shared level)"
            )
        seen[lv["level"]] = lv["dir"]
    first = levels[0]

    def fraction_set(lv: Mapping[str, Any]) -> list[float]:
        return sorted(round(float(f), 9) for f in lv["meta"].get("label_fractions") or [])

    base = {k: v for k, v in _flat(first["config"]).items() if k not in IGNORED}
    for lv in levels[1:]:
        where = f"{lv['dir']} and {first['dir']}"
        other = {k: v for k, v in _flat(lv["config"]).items() if k not in IGNORED}
        for key in sorted(set(base) | set(other)):
            if base.get(key) != other.get(key):
                raise UserError(
                    f"{where} differ in {key} ({other.get(key)!r} vs {base.get(key)!r}), not "
                    "only in synthetic.shared: they are not one axis"
                )
        for what, get in (
            ("variants", lambda x: x["variants"]),
            ("label fractions", fraction_set),
            ("tuned spaces", lambda x: _tuned(x["meta"])),
            ("world sizes", lambda x: x["meta"].get("data_sizes") or []),
        ):
            if get(lv) != get(first):
                raise UserError(
                    f"{where} differ in their {what} ({get(lv)!r} vs {get(first)!r}): one axis "
                    "needs the same study at every level"
                )


def _tuned(meta: dict[str, Any]) -> Any:
    """A study's ``--tuned`` record, its folders as a sorted list (one folder is written as a
    string, several as a list, in the order given): the same searches compare equal."""
    tuned = meta.get("tuned")
    if not isinstance(tuned, dict):
        return tuned
    given = tuned.get("from")
    return {**tuned, "from": sorted([given] if isinstance(given, str) else given or [])}


def family(
    levels: Sequence[Mapping[str, Any]], given: Sequence[str] | None = None
) -> list[tuple[str, str]]:
    """The hypotheses decided at every level and labelled share: ``given`` (``A-B`` each,
    parsed as ``study --hypotheses`` parses them, a repeat refused), else the ones the studies
    declared, which must then be the same at every level."""
    from convitac.experiments.study import hypotheses_for, parse_hypothesis

    names = list(levels[0]["variants"])
    if given:
        return hypotheses_for(names, names[0], given)
    declared = [lv["meta"].get("hypotheses") or [] for lv in levels]
    for lv, hs in zip(levels[1:], declared[1:], strict=True):
        if hs != declared[0]:
            raise UserError(
                f"{lv['dir']} and {levels[0]['dir']} declared other hypotheses ({hs} vs "
                f"{declared[0]}): give --hypotheses"
            )
    if not declared[0]:
        raise UserError(f"{levels[0]['dir']}/study.json declares no hypotheses: give --hypotheses")
    return [parse_hypothesis(h.replace(" ", ""), names) for h in declared[0]]


def _cells(
    rows: Sequence[Mapping[str, Any]], variant: str, fraction: float
) -> list[Mapping[str, Any]]:
    """The cells of ``variant`` at the labelled share ``fraction``, in seed order."""
    these = [
        r for r in rows
        if r["variant"] == variant and math.isclose(float(r["label_fraction"]), fraction)
    ]  # fmt: skip
    return sorted(these, key=lambda r: int(r["seed"]))


def _by_seed(rows: Sequence[Mapping[str, Any]], variant: str, fraction: float) -> dict[int, float]:
    return {int(r["seed"]): float(r["test_accuracy"]) for r in _cells(rows, variant, fraction)}


def _transductive(row: Mapping[str, Any]) -> bool:
    return str(row.get("stage1_transductive", "")).lower() in ("1", "true")


def stage1_by_level(level: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per variant that conditions on a Stage-1 encoder: its encoders (one per seed; the cells of
    several labelled shares share it) as ``{"transductive", "seeds", "nt_xent", "label", "below",
    "p"}``: the captured shares of the level's ceiling (none at a level that shares nothing: its
    ceiling is chance), the val NT-Xent's share below chance and the permutation p, in seed
    order."""
    out: dict[str, dict[str, Any]] = {}
    for r in sorted(level["rows"], key=lambda r: int(r["seed"])):
        x = stage1_scores(r)
        if x["nt_xent"] is None and x["p"] is None:
            continue  # no Stage 1 (or one scored before the permutation mark)
        e = out.setdefault(
            r["variant"],
            {"transductive": _transductive(r), "seeds": [], "nt_xent": [], "label": [],
             "below": [], "p": []},
        )  # fmt: skip
        seed = int(r["seed"])
        if seed in e["seeds"]:
            continue
        e["seeds"].append(seed)
        for k in ("nt_xent", "label", "below", "p"):
            if x[k] is not None:
                e[k].append(x[k])
    return out


def decide(
    levels: Sequence[Mapping[str, Any]], hypotheses: Sequence[tuple[str, str]]
) -> list[dict[str, Any]]:
    """Every (level, labelled share, hypothesis), compared over the seeds both variants ran, with
    Holm's adjustment over all of them together. One the studies cannot make (a variant missing
    at that point) is kept with ``missing`` set and no p; a one-seed comparison has no p either."""
    out = []
    fractions = sorted(
        {round(float(r["label_fraction"]), 9) for lv in levels for r in lv["rows"]}, reverse=True
    )
    for lv in sorted(levels, key=lambda x: x["bits"]):
        for f in fractions:
            for a, b in hypotheses:
                va, vb = _by_seed(lv["rows"], a, f), _by_seed(lv["rows"], b, f)
                seeds = sorted(set(va) & set(vb))
                row: dict[str, Any] = {
                    "level": lv["level"], "shared_bits": lv["bits"], "label_fraction": f,
                    "hypothesis": f"{a}-{b}", "seeds": len(seeds),
                }  # fmt: skip
                if not seeds:
                    gone = [v for v, got in ((a, va), (b, vb)) if not got]
                    row |= {"missing": ", ".join(gone) or "no common seed", "p": math.nan}
                    row |= dict.fromkeys(("mean", "low", "high"), math.nan)
                    row |= {"wins": 0, "ties": 0, "losses": 0, "diffs": {}}
                    out.append(row)
                    continue
                c = paired([va[s] for s in seeds], [vb[s] for s in seeds])
                row |= {
                    "mean": c.mean, "low": c.low, "high": c.high, "wins": c.wins,
                    "ties": c.ties, "losses": c.losses, "p": c.p, "missing": "",
                    "diffs": {s: va[s] - vb[s] for s in seeds},
                }  # fmt: skip
                out.append(row)
    adjusted = holm([r["p"] for r in out])
    for r, h in zip(out, adjusted, strict=True):
        r["holm_p"] = h
    return out


def format_axis(levels: Sequence[Mapping[str, Any]], decided: Sequence[Mapping[str, Any]]) -> str:
    """The axis as Markdown: test accuracy per level and variant, Stage 1 per level, then the
    hypotheses with Holm over the whole family."""
    from convitac.engine.pretrain import STAGE1_ALPHA
    from convitac.experiments.stats import not_trained
    from convitac.experiments.study import _num, _p

    levels = sorted(levels, key=lambda x: x["bits"])
    variants = list(levels[0]["variants"])
    fractions = sorted({r["label_fraction"] for r in decided}, reverse=True)
    lines = ["# CEC along the shared-information axis", ""]
    dirs = ", ".join(f"`{lv['level']}`: {lv['dir']}" for lv in levels)
    lines += [f"Studies: {dirs}.", ""]
    for f in fractions:
        lines += [
            f"## Test accuracy, {100 * f:g}% of the training objects labelled (mean ± std over "
            "seeds, the seeds in brackets; † n: cells not trained)",
            "",
            "| level | shared bits | " + " | ".join(variants) + " |",
            "|---|---|" + "---|" * len(variants),
        ]
        for lv in levels:
            cells = []
            for v in variants:
                these = _cells(lv["rows"], v, f)
                if not these:
                    cells.append("-")
                    continue
                m, s = mean_std([float(r["test_accuracy"]) for r in these])
                bad = sum(not_trained(r.get("best_epoch"), r.get("epochs_run")) for r in these)
                seeds = ",".join(str(int(r["seed"])) for r in these)
                cells.append(f"{m:.3f} ± {s:.3f} ({seeds})" + (f" † {bad}" if bad else ""))
            lines.append(f"| {lv['level']} | {lv['bits']:.2f} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "## Stage 1 on val, per variant that conditions on it: share of the level's ceiling "
        "captured (mean, range over seeds)",
        "",
        f"| level | shared bits | variant | encoders | aligned (permutation p <= {STAGE1_ALPHA}) "
        "| val NT-Xent below chance | NT-Xent share | same-material top-1 share |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def rng(xs: list[float], fmt: str = ".2f") -> str:
        return f"{sum(xs) / len(xs):{fmt}} ({min(xs):{fmt}} to {max(xs):{fmt}})" if xs else "-"

    for lv in levels:
        for v, e in stage1_by_level(lv).items():
            name = f"{v} (transductive)" if e["transductive"] else v
            ok = sum(p <= STAGE1_ALPHA for p in e["p"])
            lines.append(
                f"| {lv['level']} | {lv['bits']:.2f} | {name} | {len(e['seeds'])} | "
                f"{ok} of {len(e['p'])} | {rng(e['below'], '.1%')} | "
                + (f"{rng(e['nt_xent'])} | {rng(e['label'])} |" if lv["bits"] > 0 or e["nt_xent"]
                   else "no ceiling (nothing shared) | no ceiling |")
            )  # fmt: skip
    m = sum(not math.isnan(r["p"]) for r in decided)
    lines += [
        "",
        "## The declared hypotheses: test accuracy difference, 95% t interval, W/T/L, p and Holm "
        f"p over all {m} tested together",
        "",
        "| level | shared bits | labels | hypothesis | seeds | mean | 95% t interval | W/T/L | p | Holm p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in decided:
        if r["missing"]:
            lines.append(
                f"| {r['level']} | {r['shared_bits']:.2f} | {100 * r['label_fraction']:g}% | "
                f"{r['hypothesis']} | 0 | not run: {r['missing']} | - | - | - | - |"
            )
            continue
        ci = "-" if math.isnan(r["low"]) else f"[{r['low']:+.3f}, {r['high']:+.3f}]"
        lines.append(
            f"| {r['level']} | {r['shared_bits']:.2f} | {100 * r['label_fraction']:g}% | "
            f"{r['hypothesis']} | {r['seeds']} | {_num(r['mean'], '+.3f')} | {ci} | "
            f"{r['wins']}/{r['ties']}/{r['losses']} | {_p(r['p'])} | {_p(r['holm_p'])} |"
        )
    return "\n".join(lines) + "\n"


def plot_axis(
    levels: Sequence[Mapping[str, Any]], decided: Sequence[Mapping[str, Any]], path: Path
) -> Path:
    """One panel per labelled share: each hypothesis's gain against shared bits, every seed a
    dot and the mean a line; the last panel: Stage 1's captured share per level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fractions = sorted({r["label_fraction"] for r in decided}, reverse=True)
    hyps = list(dict.fromkeys(r["hypothesis"] for r in decided))
    n = len(fractions) + 1
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.8), dpi=110, squeeze=False)
    bits = sorted({lv["bits"] for lv in levels})
    names = {lv["bits"]: lv["level"] for lv in levels}
    ticks = [f"{b:g}\n{names[b]}" for b in bits]
    for ax, f in zip(axes[0], fractions, strict=False):
        for j, h in enumerate(hyps):
            these = sorted(
                (r for r in decided
                 if r["hypothesis"] == h and r["label_fraction"] == f and not r["missing"]),
                key=lambda r: r["shared_bits"],
            )  # fmt: skip
            shift = (j - (len(hyps) - 1) / 2) * 0.08
            xs = [r["shared_bits"] + shift for r in these]
            (line,) = ax.plot(xs, [r["mean"] for r in these], "-", lw=1.5, label=h)
            for x, r in zip(xs, these, strict=True):
                ds = list(r["diffs"].values())
                ax.plot([x] * len(ds), ds, "o", color=line.get_color(), alpha=0.55, ms=4)
        ax.axhline(0, color="k", lw=0.7)
        ax.set_xticks(bits, ticks)
        ax.set_xlabel("bits of the material both modalities carry")
        ax.set_ylabel("test accuracy difference")
        ax.set_title(f"CEC's gain, {100 * f:g}% labels (a dot per seed)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[0][-1]
    # variant -> its encoders' (shared bits, captured share) per score
    encoders: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for lv in levels:
        for v, e in stage1_by_level(lv).items():
            name = f"{v} (transductive)" if e["transductive"] else v
            got = encoders.setdefault(name, {"NT-Xent": [], "same-material top-1": []})
            got["NT-Xent"] += [(lv["bits"], x) for x in e["nt_xent"]]
            got["same-material top-1"] += [(lv["bits"], x) for x in e["label"]]
    for name, scores in encoders.items():
        for (label, pts), style in zip(scores.items(), ("o-", "s--"), strict=True):
            if not pts:
                continue
            xs = sorted({b for b, _ in pts})
            means = [sum(y for b, y in pts if b == x) / sum(b == x for b, _ in pts) for x in xs]
            (line,) = ax.plot(xs, means, style, label=f"{name}: {label}")
            ax.plot(*zip(*pts, strict=True), ".", color=line.get_color(), alpha=0.5)
    ax.axhline(0, color="k", lw=0.7)
    ax.axhline(0.5, color="grey", ls="--", lw=0.7)
    ax.set_xticks(bits, ticks)
    ax.set_xlabel("bits of the material both modalities carry")
    ax.set_ylabel("share of the level's Stage-1 ceiling (val)")
    ax.set_title("Stage 1: what the encoder CEC reads captured", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def select_fractions(level: dict[str, Any], fractions: Sequence[float]) -> dict[str, Any]:
    """The level read at these labelled shares only: its rows and its recorded
    ``label_fractions`` cut to them (a :class:`UserError` naming the study and what it has when
    one is missing). For levels whose studies ran more shares than another level has so far."""
    have = [float(f) for f in level["meta"].get("label_fractions") or []]
    missing = [f for f in fractions if not any(math.isclose(f, h) for h in have)]
    if missing:
        raise UserError(
            f"{level['dir']}: no label fraction {missing} (its study ran {have}); "
            "--label-fractions must name shares every level ran"
        )
    rows = [r for r in level["rows"]
            if any(math.isclose(float(r["label_fraction"]), f) for f in fractions)]  # fmt: skip
    meta = {**level["meta"], "label_fractions": [float(f) for f in fractions]}
    return {**level, "rows": rows, "meta": meta}


def combine(
    studies: Sequence[str | Path],
    out: str | Path,
    hypotheses: Sequence[str] | None = None,
    label_fractions: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Read the levels' studies, check they form one axis, decide the hypotheses (``A-B`` each;
    by default the ones the studies declared) and write ``axis.csv``, ``axis.md`` and
    ``axis.png`` in ``out``; returns ``{"levels", "hypotheses", "decided", "files"}``.
    ``label_fractions`` reads every level at those labelled shares only (the Holm family is then
    those shares' hypotheses)."""
    levels = [read_level(s) for s in studies]
    if label_fractions:
        levels = [select_fractions(lv, label_fractions) for lv in levels]
    check_levels(levels)
    hyps = family(levels, hypotheses)
    decided = decide(levels, hyps)
    if all(r["missing"] for r in decided):
        raise UserError(
            f"none of the hypotheses {['-'.join(h) for h in hyps]} has cells of both variants in "
            f"these studies ({', '.join(str(lv['dir']) for lv in levels)})"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "axis.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=AXIS_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(decided)
    (out / "axis.md").write_text(format_axis(levels, decided))
    png = plot_axis(levels, decided, out / "axis.png")
    return {
        "levels": levels,
        "hypotheses": hyps,
        "decided": decided,
        "files": {"csv": out / "axis.csv", "md": out / "axis.md", "png": png},
    }
