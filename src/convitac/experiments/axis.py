"""The shared-information axis across studies: one ``convitac study`` per ``synthetic.shared``
level, read together.

Each level is its own study (its own world, so its own ``--out``); this module lines them up by
the bits of a material both modalities carry (:func:`~convitac.data.worlds.materials.shared_bits`)
and decides the declared hypotheses (by default ``cec - no_cec``, ``cec - random_frozen`` and
``cec - learned``) at every level and labelled share as **one** Holm family: a gain claimed at
one level has paid for being looked for at all of them. Beside the gains it reports what Stage 1
captured of each level's ceiling (the encoders the ``cec`` variants condition on), since a level
whose Stage 1 did not align cannot show what CEC does with an alignment.

The studies must differ in ``synthetic.shared`` only (every other option of their resolved
configurations equal) and share their variants' names: otherwise the levels would differ in more
than the axis and the comparison would not be one.

Outputs in ``out``: ``axis.csv`` (one row per level, labelled share and hypothesis), ``axis.md``
(the tables) and ``axis.png`` (the gains against shared bits, one panel per labelled share, each
seed drawn; the last panel Stage 1's captured share per level).
"""

from __future__ import annotations

import copy
import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from convitac.errors import UserError
from convitac.experiments.stats import holm, mean_std, paired

HYPOTHESES: tuple[tuple[str, str], ...] = (
    ("cec", "no_cec"),
    ("cec", "random_frozen"),
    ("cec", "learned"),
)
AXIS_COLUMNS = [
    "level", "shared_bits", "label_fraction", "hypothesis", "seeds", "mean", "low", "high",
    "wins", "ties", "losses", "p", "holm_p",
]  # fmt: skip


def _flat(cfg: Mapping[str, Any]) -> dict[str, Any]:
    return {
        f"{s}.{k}": v for s, sec in cfg.items() if isinstance(sec, dict) for k, v in sec.items()
    }


def read_level(study: str | Path) -> dict[str, Any]:
    """One study of the axis: ``{"dir", "level", "bits", "config", "variants", "rows"}``."""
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
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{meta_path}: not a study's record ({e})") from None
    if dataset != "synthetic":
        raise UserError(
            f"{study}: data.dataset is {dataset!r}; the shared-information axis is a synthetic "
            "world's (synthetic.shared)"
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
        "variants": list(meta.get("variants", {})),
        "rows": rows,
    }


def check_levels(levels: Sequence[Mapping[str, Any]]) -> None:
    """The studies differ in ``synthetic.shared`` only, once per level (a :class:`UserError`
    naming the first difference otherwise)."""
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
    ignore = {"synthetic.shared", "run.out_dir", "run.name", "run.progress", "synthetic.cache"}
    base = {k: v for k, v in _flat(first["config"]).items() if k not in ignore}
    for lv in levels[1:]:
        other = {k: v for k, v in _flat(lv["config"]).items() if k not in ignore}
        for key in sorted(set(base) | set(other)):
            if base.get(key) != other.get(key):
                raise UserError(
                    f"{lv['dir']} and {first['dir']} differ in {key} ({other.get(key)!r} vs "
                    f"{base.get(key)!r}), not only in synthetic.shared: they are not one axis"
                )


def _by_seed(rows: Sequence[Mapping[str, Any]], variant: str, fraction: float) -> dict[int, float]:
    return {
        int(r["seed"]): float(r["test_accuracy"])
        for r in rows
        if r["variant"] == variant and math.isclose(float(r["label_fraction"]), fraction)
    }


def stage1_by_level(level: Mapping[str, Any]) -> dict[str, list[tuple[int, float]]]:
    """Per kind of encoder (``inductive`` / ``transductive``), each seed's captured share of the
    level's ceiling: ``nt_xent`` and ``label`` (same-material top-1) shares, one encoder per seed
    and kind (the cells of several labelled shares and variants share it)."""
    out: dict[str, list[tuple[int, float]]] = {}
    seen: set[tuple[str, int]] = set()
    for r in level["rows"]:
        if r.get("stage1_val_captured") in (None, ""):
            continue
        kind = "transductive" if r.get("stage1_transductive") in (True, 1, "1", "True") else ""
        kind = kind or "inductive"
        seed = int(r["seed"])
        if (kind, seed) in seen:
            continue
        seen.add((kind, seed))
        out.setdefault(f"{kind} nt_xent", []).append((seed, float(r["stage1_val_captured"])))
        if r.get("stage1_val_label_captured") not in (None, ""):
            out.setdefault(f"{kind} label", []).append(
                (seed, float(r["stage1_val_label_captured"]))
            )
    return out


def decide(
    levels: Sequence[Mapping[str, Any]],
    hypotheses: Sequence[tuple[str, str]] = HYPOTHESES,
) -> list[dict[str, Any]]:
    """Every (level, labelled share, hypothesis) compared over the seeds both variants ran, with
    Holm's adjustment over all of them together (rows without two seeds carry no p)."""
    out = []
    for lv in sorted(levels, key=lambda x: x["bits"]):
        fractions = sorted({float(r["label_fraction"]) for r in lv["rows"]}, reverse=True)
        for f in fractions:
            for a, b in hypotheses:
                va, vb = _by_seed(lv["rows"], a, f), _by_seed(lv["rows"], b, f)
                seeds = sorted(set(va) & set(vb))
                if not seeds:
                    continue
                c = paired([va[s] for s in seeds], [vb[s] for s in seeds])
                out.append({
                    "level": lv["level"], "shared_bits": lv["bits"], "label_fraction": f,
                    "hypothesis": f"{a}-{b}", "seeds": len(seeds), "mean": c.mean,
                    "low": c.low, "high": c.high, "wins": c.wins, "ties": c.ties,
                    "losses": c.losses, "p": c.p,
                    "diffs": {s: va[s] - vb[s] for s in seeds},
                })  # fmt: skip
    adjusted = holm([r["p"] for r in out])
    for r, h in zip(out, adjusted, strict=True):
        r["holm_p"] = h
    return out


def _fmt(x: float, spec: str = "+.3f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def format_axis(levels: Sequence[Mapping[str, Any]], decided: Sequence[Mapping[str, Any]]) -> str:
    """The axis as Markdown: test accuracy per level and variant, Stage 1 per level, then the
    hypotheses with Holm over the whole family."""
    levels = sorted(levels, key=lambda x: x["bits"])
    variants = list(dict.fromkeys(r["variant"] for lv in levels for r in lv["rows"]))
    fractions = sorted(
        {float(r["label_fraction"]) for lv in levels for r in lv["rows"]}, reverse=True
    )
    lines = ["# CEC along the shared-information axis", ""]
    dirs = ", ".join(f"`{lv['level']}`: {lv['dir']}" for lv in levels)
    lines += [f"Studies: {dirs}.", ""]
    for f in fractions:
        lines += [
            f"## Test accuracy, {100 * f:g}% of the training objects labelled (mean ± std over "
            "seeds, seeds in brackets)",
            "",
            "| level | shared bits | " + " | ".join(variants) + " |",
            "|---|---|" + "---|" * len(variants),
        ]
        for lv in levels:
            cells = []
            for v in variants:
                vals = list(_by_seed(lv["rows"], v, f).values())
                if not vals:
                    cells.append("-")
                    continue
                m, s = mean_std(vals)
                cells.append(f"{m:.3f} ± {s:.3f} ({len(vals)})")
            lines.append(f"| {lv['level']} | {lv['bits']:.2f} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "## Stage 1 on val: share of the level's ceiling captured (mean, range over seeds)",
        "",
        "| level | shared bits | encoder | NT-Xent share | same-material top-1 share | seeds |",
        "|---|---|---|---|---|---|",
    ]
    for lv in levels:
        s1 = stage1_by_level(lv)
        for kind in ("inductive", "transductive"):
            nt = [x for _, x in s1.get(f"{kind} nt_xent", [])]
            lab = [x for _, x in s1.get(f"{kind} label", [])]
            if not nt:
                continue

            def rng(xs: list[float]) -> str:
                if not xs:
                    return "-"
                return f"{sum(xs) / len(xs):.2f} ({min(xs):.2f} to {max(xs):.2f})"

            lines.append(
                f"| {lv['level']} | {lv['bits']:.2f} | {kind} | {rng(nt)} | {rng(lab)} | {len(nt)} |"
            )
    m = sum(not math.isnan(r["p"]) for r in decided)
    lines += [
        "",
        f"## The declared hypotheses: test accuracy difference, 95% t interval, W/T/L, p and Holm p "
        f"over all {m} together",
        "",
        "| level | shared bits | labels | hypothesis | seeds | mean | 95% t interval | W/T/L | p | Holm p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in decided:
        lines.append(
            f"| {r['level']} | {r['shared_bits']:.2f} | {100 * r['label_fraction']:g}% | "
            f"{r['hypothesis']} | {r['seeds']} | {_fmt(r['mean'])} | "
            f"[{_fmt(r['low'])}, {_fmt(r['high'])}] | {r['wins']}/{r['ties']}/{r['losses']} | "
            f"{_fmt(r['p'], '.3f')} | {_fmt(r['holm_p'], '.3f')} |"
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
                (r for r in decided if r["hypothesis"] == h and r["label_fraction"] == f),
                key=lambda r: r["shared_bits"],
            )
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
    for key, style in (("inductive nt_xent", "o-"), ("inductive label", "s--"),
                       ("transductive nt_xent", "^:")):  # fmt: skip
        pts = [(lv["bits"], x) for lv in levels for _, x in stage1_by_level(lv).get(key, [])]
        if not pts:
            continue
        means = {}
        for b in bits:
            xs = [x for bb, x in pts if bb == b]
            if xs:
                means[b] = sum(xs) / len(xs)
        (line,) = ax.plot(list(means), list(means.values()), style, label=key.replace("_", "-"))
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


def combine(
    studies: Sequence[str | Path],
    out: str | Path,
    hypotheses: Sequence[tuple[str, str]] = HYPOTHESES,
) -> dict[str, Any]:
    """Read the levels' studies, check they form one axis, decide and write ``axis.csv``,
    ``axis.md`` and ``axis.png`` in ``out``; returns ``{"levels", "decided", "files"}``."""
    levels = [read_level(s) for s in studies]
    check_levels(levels)
    decided = decide(levels, hypotheses)
    if not decided:
        raise UserError(
            f"none of the hypotheses {['-'.join(h) for h in hypotheses]} has both variants in "
            "these studies"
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
        "levels": copy.copy(levels),
        "decided": decided,
        "files": {"csv": out / "axis.csv", "md": out / "axis.md", "png": png},
    }
