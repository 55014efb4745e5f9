"""``convitac explain``: pictures per modality, with and without CEC, and the scores behind them.

For each model: Grad-CAM of the predicted class on the last camera frame and the last tactile
frame, and (with CEC) where the queries attend in the fused features. Scored against the true
contact over the whole split: vision's region is a disc around the sensor tip in the last camera
frame (``meta["contact_px"]``, radius ``contact_radius`` x image size), touch's region is the
contact mask of the last tactile frame (``meta["contact_mask"]``). Two numbers per map: the share
of its mass inside the region (a uniform map scores the region's area share, printed beside it)
and the pointing-game hit rate (is the maximum inside the region). Each beside two baselines a
map must beat to say it finds *this sample's* contact: a centred prior (a Gaussian at the image
centre, as spread out as the map) and the same model's map of another sample (shuffled).
:func:`explain_study` scores the cells of a study over its seeds.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from convitac.data.preprocess import model_inputs
from convitac.explain.attention import cec_attention_maps
from convitac.explain.gradcam import modality_cams
from convitac.explain.pca import pca_2d
from convitac.explain.scores import (
    centred_prior,
    derangement,
    disc_mask,
    energy_share,
    pointing_hit,
)

MODALITIES = ("vision", "touch")
SCORE_COLUMNS = [
    "model",
    "map",
    "modality",
    "n",
    "energy_in_contact",
    "energy_std",
    "pointing_hit_rate",
    "pointing_std",
    "energy_prior",
    "pointing_prior",
    "energy_shuffled",
    "pointing_shuffled",
    "region_area",
]


def label_of(spec: dict[str, Any]) -> str:
    kw = spec.get("kwargs", {})
    cond = kw.get("conditioning", "both")
    if cond == "none":
        return "without CEC"
    source = kw.get("conditioning_source", "stage1")
    return "with CEC" if source == "stage1" else f"CEC ({source})"


def has_contact_truth(ds: Any) -> bool:
    meta = getattr(ds, "meta", {})
    return "contact_px" in meta and "contact_mask" in meta


def contact_regions(ds: Any, idx: np.ndarray, size: int, radius: float) -> dict[str, np.ndarray]:
    """Ground-truth regions ``{"vision": (B, H, W), "touch": (B, H, W)}`` or ``{}`` without meta."""
    if not has_contact_truth(ds):
        return {}
    meta = ds.meta
    vis = np.stack([disc_mask(np.asarray(meta["contact_px"][i])[-1], size, radius) for i in idx])
    tac = np.stack([np.asarray(meta["contact_mask"][i], bool) for i in idx])
    return {"vision": vis, "touch": tac}


def _maps(model: nn.Module, batch: dict[str, Any], device: torch.device) -> dict[str, np.ndarray]:
    v = model_inputs(model, batch["vision"].to(device), "vision")
    t = model_inputs(model, batch["touch"].to(device), "touch")
    cams = modality_cams(model, v, t)
    maps = {f"gradcam/{m}": cams[m][:, -1] for m in MODALITIES}  # last frame of each modality
    att = cec_attention_maps(model, v, t)
    if att is not None:
        maps.update({f"attention/{m}": att[m] for m in MODALITIES})
    return maps


def explain(
    entries: Sequence[tuple[str, nn.Module]],
    ds: Any,
    out: str | Path,
    n: int = 16,
    max_score: int | None = None,
    contact_radius: float = 0.12,
    class_names: Sequence[str] | None = None,
    task: str = "material",
    device: str = "cpu",
    batch_size: int = 32,
) -> dict[str, Any]:
    """Write per-modality PNGs, a grid PNG, a PCA PNG and (with ground truth) ``scores.csv``.

    Args:
        entries: ``(label, model)`` pairs, e.g. ``[("without CEC", m0), ("with CEC", m1)]``.
        ds: the split to explain (an ArrayDataset); ``n`` samples are drawn, ``max_score`` (all
            by default) are scored.
    Returns:
        ``{"files": [...], "scores": rows}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = torch.device(device)
    size = int(ds[0]["vision"].shape[-1])
    m_total = len(ds) if max_score is None else min(len(ds), max_score)
    show = np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int)
    pictures: dict[str, dict[str, np.ndarray]] = {}
    kept: dict[tuple[str, str], list[np.ndarray]] = {}  # every scored map, for the baselines
    masks: dict[str, list[np.ndarray]] = {m: [] for m in MODALITIES}
    features: dict[str, list[np.ndarray]] = {}
    labels: list[np.ndarray] = []
    has_truth = has_contact_truth(ds)
    areas: dict[str, list[float]] = {m: [] for m in MODALITIES}
    for name, model in entries:
        model.to(dev).eval()
        pictures[name] = _maps(model, ds.get_batch(show), dev)
        features[name] = []
    for start in range(0, m_total, batch_size):
        idx = np.arange(start, min(start + batch_size, m_total))
        batch = ds.get_batch(idx)
        labels.append(batch["labels"][task].numpy())
        regions = contact_regions(ds, idx, size, contact_radius * size)
        for m in regions:
            areas[m].extend(regions[m].mean((1, 2)).tolist())
            masks[m].extend(regions[m])
        for name, model in entries:
            with torch.no_grad():
                v, t = (
                    model_inputs(model, batch["vision"].to(dev), "vision"),
                    model_inputs(model, batch["touch"].to(dev), "touch"),
                )
                features[name].append(model.forward_features(v, t).float().cpu().numpy())  # type: ignore[operator]
            if not regions:
                continue
            for key, maps in _maps(model, batch, dev).items():
                kept.setdefault((name, key), []).extend(np.asarray(maps, np.float32))
    files = _figures(pictures, ds, show, out, contact_radius, size, has_truth)
    mass_rows = attention_masses(entries, ds, m_total, dev, batch_size)
    if mass_rows:
        with (out / "attention_mass.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["model", "n", "attention_vision", "attention_touch"])
            w.writeheader()
            w.writerows(mass_rows)
        files.append(out / "attention_mass.csv")
    files.append(_pca_figure(features, np.concatenate(labels), out / "pca.png", class_names))
    score_rows = [score_maps(name, key, maps, masks, areas) for (name, key), maps in kept.items()]
    if score_rows:
        with (out / "scores.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=SCORE_COLUMNS)
            w.writeheader()
            w.writerows(score_rows)
        files.append(out / "scores.csv")
    return {"files": files, "scores": score_rows, "attention_mass": mass_rows}


def attention_masses(
    entries: Sequence[tuple[str, nn.Module]], ds: Any, n: int, device: torch.device, batch_size: int
) -> list[dict[str, Any]]:
    """Per model with CEC over ``concat`` fusion: the mean share of its attention on the vision
    and on the touch keys over the first ``n`` samples (:func:`~convitac.engine.modality.
    attention_mass`); models without such keys are left out."""
    from convitac.engine.modality import attention_mass

    rows = []
    for name, model in entries:
        mass = attention_mass(model, ds.subset(np.arange(n)), device, None, None, batch_size)
        if mass is not None:
            rows.append({"model": name, "n": n, **mass})
    return rows


def score_maps(
    name: str,
    key: str,
    maps: Sequence[np.ndarray],
    masks: dict[str, list[np.ndarray]],
    areas: dict[str, list[float]],
) -> dict[str, Any]:
    """One model's map against the true regions, and its two baselines on the same regions."""
    kind, modality = key.split("/")
    regions = masks[modality]
    shuffle = derangement(len(maps)) if len(maps) > 1 else np.zeros(1, dtype=np.int64)
    own = [(energy_share(c, m), pointing_hit(c, m)) for c, m in zip(maps, regions, strict=True)]
    prior = [
        (energy_share(p, m), pointing_hit(p, m))
        for p, m in ((centred_prior(c), m) for c, m in zip(maps, regions, strict=True))
    ]
    other = [
        (energy_share(maps[j], m), pointing_hit(maps[j], m))
        for j, m in zip(shuffle.tolist(), regions, strict=True)
    ]
    e, p = np.array([v[0] for v in own]), np.array([v[1] for v in own], dtype=float)
    return {
        "model": name,
        "map": kind,
        "modality": modality,
        "n": len(own),
        "energy_in_contact": float(e.mean()),
        "energy_std": float(e.std()),
        "pointing_hit_rate": float(p.mean()),
        "pointing_std": float(p.std()),
        "energy_prior": float(np.mean([v[0] for v in prior])),
        "pointing_prior": float(np.mean([v[1] for v in prior])),
        "energy_shuffled": float(np.mean([v[0] for v in other])),
        "pointing_shuffled": float(np.mean([v[1] for v in other])),
        "region_area": float(np.mean(areas[modality])),
    }


def format_scores(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        "| model | map | modality | n | energy in contact | centred prior | shuffled | "
        "pointing hit rate | centred prior | shuffled | region area (uniform map) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['map']} | {r['modality']} | {r['n']} | "
            f"{r['energy_in_contact']:.3f} ± {r['energy_std']:.3f} | {r['energy_prior']:.3f} | "
            f"{r['energy_shuffled']:.3f} | {r['pointing_hit_rate']:.3f} ± {r['pointing_std']:.3f} | "
            f"{r['pointing_prior']:.3f} | {r['pointing_shuffled']:.3f} | {r['region_area']:.3f} |"
        )
    return "\n".join(lines)


def _frame(ds: Any, i: int, modality: str) -> np.ndarray:
    return np.asarray(ds[int(i)][modality][-1].permute(1, 2, 0).numpy())  # (H, W, 3) uint8


def _figures(
    pictures: dict[str, dict[str, np.ndarray]],
    ds: Any,
    show: np.ndarray,
    out: Path,
    radius: float,
    size: int,
    has_truth: bool,
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    columns = [
        (name, key)
        for name, maps in pictures.items()
        for key in ("gradcam", "attention")
        if any(k.startswith(key) for k in maps)
    ]

    def panel(axes_row: Any, i: int, j: int, modality: str) -> None:
        img = _frame(ds, i, modality)
        axes_row[0].imshow(img)
        if has_truth:
            if modality == "vision":
                xy = np.asarray(ds.meta["contact_px"][i])[-1]
                axes_row[0].add_patch(
                    plt.Circle(xy, radius * size, fill=False, color="white", lw=1)
                )
            else:
                axes_row[0].contour(
                    np.asarray(ds.meta["contact_mask"][i]), [0.5], colors="white", linewidths=0.8
                )
        for c, (name, key) in enumerate(columns, 1):
            axes_row[c].imshow(img)
            axes_row[c].imshow(
                pictures[name][f"{key}/{modality}"][j], cmap="jet", alpha=0.5, vmin=0, vmax=1
            )

    titles = ["input"] + [
        f"{'Grad-CAM' if k == 'gradcam' else 'attention'}\n{n}" for n, k in columns
    ]
    for modality in MODALITIES:
        fig, axes = plt.subplots(
            len(show), len(titles), figsize=(1.6 * len(titles), 1.6 * len(show)), squeeze=False
        )
        for j, i in enumerate(show):
            panel(axes[j], int(i), j, modality)
        for c, t in enumerate(titles):
            axes[0, c].set_title(t, fontsize=7)
        for ax in axes.flat:
            ax.set_axis_off()
        fig.suptitle(f"{modality}: last frame", fontsize=9)
        fig.tight_layout()
        path = out / f"gradcam_{modality}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        files.append(path)
    # the grid: both modalities side by side for the first few samples
    k = min(len(show), 6)
    fig, axes = plt.subplots(
        k, 2 * len(titles), figsize=(1.5 * 2 * len(titles), 1.5 * k), squeeze=False
    )
    for j in range(k):
        panel(axes[j, : len(titles)], int(show[j]), j, "vision")
        panel(axes[j, len(titles) :], int(show[j]), j, "touch")
    for c, t in enumerate(titles):
        axes[0, c].set_title("vision " + t, fontsize=6)
        axes[0, len(titles) + c].set_title("touch " + t, fontsize=6)
    for ax in axes.flat:
        ax.set_axis_off()
    fig.tight_layout()
    path = out / "grid.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    files.append(path)
    return files


def _pca_figure(
    features: dict[str, list[np.ndarray]],
    labels: np.ndarray,
    path: Path,
    class_names: Sequence[str] | None,
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(features), figsize=(3.6 * len(features), 3.4), squeeze=False)
    for ax, (name, chunks) in zip(axes[0], features.items(), strict=True):
        xy, ratio = pca_2d(np.concatenate(chunks))
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=labels, cmap="tab20", s=6)
        ax.set_xlabel(f"PC1 ({100 * ratio[0]:.1f}% of variance)")
        ax.set_ylabel(f"PC2 ({100 * ratio[1]:.1f}%)")
        ax.set_title(f"{name}: pooled features", fontsize=9)
    handles, _ = sc.legend_elements()
    names = list(class_names) if class_names else [str(c) for c in np.unique(labels)]
    fig.legend(handles, names[: len(handles)], fontsize=6, loc="center right")
    fig.tight_layout(rect=(0, 0, 0.85, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def explain_study(
    study: str | Path,
    variants: Sequence[str],
    out: str | Path,
    split: str = "test",
    max_score: int | None = None,
    contact_radius: float = 0.12,
    n: int = 8,
) -> dict[str, Any]:
    """Score the maps of a study's cells (labelled share 1) over its seeds, beside the baselines.

    Per seed and variant: :func:`explain` on that cell's export and that seed's data. Then, over
    the seeds, the mean and spread of each score and the paired difference of the map against
    each baseline (95% t interval, W/T/L). Writes ``scores_over_seeds.csv`` and ``.md`` in
    ``out`` (and each seed's pictures under ``out/seedN``).
    """
    from convitac.config import config_from_dict
    from convitac.data import create_dataset
    from convitac.engine.checkpoint import load_model_and_spec
    from convitac.engine.saved import run_config
    from convitac.errors import UserError
    from convitac.experiments.stats import mean_std, paired
    from convitac.experiments.study import read_results

    study, out = Path(study), Path(out)
    cells = [r for r in read_results(study / "results.csv") if float(r["label_fraction"]) == 1.0]
    missing = [v for v in variants if v not in {r["variant"] for r in cells}]
    if missing:
        raise UserError(f"{study} has no cells of variant(s) {missing}")
    per_seed: list[dict[str, Any]] = []
    for r in sorted(cells, key=lambda r: (r["seed"], r["variant"])):
        if r["variant"] not in variants:
            continue
        run = study / "runs" / f"seed{r['seed']}" / f"{r['variant']}-{r['cell'][:8]}"
        model, spec = load_model_and_spec(run / "export")
        cfg = config_from_dict(
            {k: v for k, v in run_config(run).items() if k in ("data", "synthetic")}
        )
        cfg.data.task = spec["task"]
        ds = create_dataset(cfg)[split]
        res = explain(
            [(r["variant"], model)],
            ds,
            out / f"seed{r['seed']}" / r["variant"],
            n=n,
            max_score=max_score,
            contact_radius=contact_radius,
            task=spec["task"],
        )
        per_seed += [{**row, "seed": r["seed"]} for row in res["scores"]]
    keys = sorted({(x["model"], x["map"], x["modality"]) for x in per_seed})
    summary = []
    for key in keys:
        mine = sorted((x for x in per_seed if (x["model"], x["map"], x["modality"]) == key),
                      key=lambda x: x["seed"])  # fmt: skip
        entry: dict[str, Any] = dict(zip(("model", "map", "modality"), key, strict=True))
        entry["k"] = len(mine)
        for metric in ("energy", "pointing"):
            own = [
                x["energy_in_contact" if metric == "energy" else "pointing_hit_rate"] for x in mine
            ]
            entry[metric] = mean_std(own)
            for base in ("prior", "shuffled"):
                other = [x[f"{metric}_{base}"] for x in mine]
                entry[f"{metric}_{base}"] = mean_std(other)
                entry[f"{metric}_vs_{base}"] = paired(own, other)
        summary.append(entry)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "scores_over_seeds.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["seed", *SCORE_COLUMNS])
        w.writeheader()
        w.writerows(per_seed)
    lines = [
        f"# Explanations scored over {len({x['seed'] for x in per_seed})} seeds ({split} split)",
        "",
        "Mean ± std over seeds; beside each score, the map minus a baseline: mean [95% t "
        "interval] W/T/L over seeds (centred prior: a Gaussian at the centre as spread out as "
        "the map; shuffled: the same model's map of another sample).",
        "",
        "| model | map | modality | K | energy in contact | - centred prior | - shuffled | "
        "pointing hit rate | - centred prior | - shuffled |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in summary:
        cells_md = []
        for metric in ("energy", "pointing"):
            m, sd = e[metric]
            cells_md.append(f"{m:.3f} ± {sd:.3f}")
            for base in ("prior", "shuffled"):
                d = e[f"{metric}_vs_{base}"]
                ci = f" [{d.low:+.3f}, {d.high:+.3f}]" if d.k > 1 else ""
                cells_md.append(f"{d.mean:+.3f}{ci} {d.wtl}")
        lines.append(
            f"| {e['model']} | {e['map']} | {e['modality']} | {e['k']} | "
            + " | ".join(cells_md)
            + " |"
        )
    (out / "scores_over_seeds.md").write_text("\n".join(lines) + "\n")
    return {"summary": summary, "rows": per_seed, "files": [out / "scores_over_seeds.md"]}
