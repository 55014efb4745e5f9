"""The study runner: cells, files, resumability and statistics checked by hand."""

import csv
import math

import pytest

from convitac.config import build_config
from convitac.experiments.demo import QUICK
from convitac.experiments.stats import paired, t_quantile_975
from convitac.experiments.study import parse_variant, run_study

TINY = {**QUICK, "synthetic.num_samples": 192, "run.progress": "false"}


def _hand_check(out, variants, reference):
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    by = {(int(r["seed"]), r["variant"]): float(r["test_accuracy"]) for r in rows}
    seeds = sorted({s for s, _ in by})
    md = (out / "results.md").read_text()
    for v in variants:
        if v == reference:
            continue
        d = [by[s, v] - by[s, reference] for s in seeds]
        m = sum(d) / len(d)
        sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
        half = t_quantile_975(len(d) - 1) * sd / math.sqrt(len(d))
        wins = sum(x > 0 for x in d)
        line = next(
            line for line in md.splitlines() if line.startswith(f"| {v} | {len(d)} | {m:+.3f}")
        )
        assert f"[{m - half:+.3f}, {m + half:+.3f}]" in line and f"{wins}/{len(d)}" in line
    return rows


def test_tiny_study_writes_files_and_statistics_match_a_hand_computation(tmp_path):
    cfg = build_config(None, TINY)
    variants = ["no_cec", "cec", "learned"]
    res = run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    for f in ("results.csv", "results.md", "study.png"):
        assert (tmp_path / f).is_file() and (tmp_path / f).stat().st_size > 0, f
    rows = _hand_check(tmp_path, variants, "no_cec")
    assert len(rows) == 6
    assert all(float(r["val_accuracy"]) >= 0 for r in rows)
    # one Stage 1 per seed, shared by the variants that need it
    assert len(list((tmp_path / "runs" / "seed0").glob("stage1-*"))) == 1
    # resumable: a rerun finds every cell done and trains nothing
    before = (tmp_path / "results.csv").read_text()
    again = run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    assert (tmp_path / "results.csv").read_text() == before
    assert again["summary"]["cec"]["k"] == 2 == res["summary"]["cec"]["k"]


def test_variant_parsing_and_rejections(tmp_path):
    assert parse_variant("cec_residual")[1]["model.cec_residual"] is True
    name, over = parse_variant("wide:model.embed_dim=64,train.lr=0.01")
    assert name == "wide" and over == {"model.embed_dim": "64", "train.lr": "0.01"}
    with pytest.raises(ValueError, match="unknown variant"):
        parse_variant("cecc")
    with pytest.raises(ValueError, match="changes the data"):
        run_study(build_config(None, TINY), ["no_cec", "x:synthetic.noise=0.1"], [0], tmp_path)


def test_paired_statistics_by_hand():
    p = paired([0.8, 0.9, 0.7, 0.75], [0.7, 0.85, 0.72, 0.75])
    d = [0.1, 0.05, -0.02, 0.0]
    m = sum(d) / 4
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / 3)
    assert p.mean == pytest.approx(m) and p.std == pytest.approx(sd)
    assert p.high - p.mean == pytest.approx(3.1824 * sd / 2)
    assert (p.wins, p.ties, p.k) == (2, 1, 4)


@pytest.mark.slow
def test_demo_study_machinery_two_seeds_one_epoch(tmp_path):
    """The demo preset's study at one epoch: all files, and statistics equal a hand computation."""
    cfg = build_config(
        "demo", {"train.epochs": 1, "contrastive.epochs": 1, "run.progress": "false"}
    )
    variants = ["no_cec", "learned", "random_frozen", "cec"]
    run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    assert (tmp_path / "study.png").is_file()
    assert len(_hand_check(tmp_path, variants, "no_cec")) == 8
