"""Fair comparison: full schedules by default, opt-in early stopping after a minimum, the
"not trained" mark, and Holm families checked by hand (values, not prefixes)."""

import json
import math

import pytest
from scipy import stats

from convitac.config import build_config
from convitac.engine.loop import patience_stop
from convitac.experiments.demo import QUICK
from convitac.experiments.stats import holm_threshold, not_trained

TINY = {**QUICK, "synthetic.num_samples": 192, "run.progress": "false"}


def test_patience_counts_from_min_epochs_and_is_off_by_default():
    assert patience_stop(30, 0, 0.5, None) is None  # no patience: the whole schedule runs
    assert patience_stop(3, 0, 0.5, 3) is not None  # epochs 1..3 without a better val
    assert patience_stop(2, 0, 0.5, 3) is None
    # min_epochs 10: never before epoch 10, and the patience starts at epoch 10
    assert all(patience_stop(e, 0, 0.5, 3, 10) is None for e in range(12))
    assert patience_stop(12, 0, 0.5, 3, 10) is not None  # epochs 11, 12, 13 (1-based) past 10
    assert patience_stop(12, 11, 0.5, 3, 10) is None  # a better val at epoch 12 resets it
    assert "train.min_epochs 10" in patience_stop(12, 0, 0.5, 3, 10)


def test_min_epochs_beyond_the_schedule_is_refused():
    from convitac.config import validate

    with pytest.raises(ValueError, match=r"train.min_epochs \(9\) must be <= train.epochs \(4\)"):
        validate(build_config(None, {"train.epochs": 4, "train.min_epochs": 9}))


def _epoch_rows(run_dir):
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    return [r for r in rows if "train_loss" in r]


def test_a_run_trains_its_whole_schedule_and_the_cosine_reaches_zero(tmp_path):
    from convitac.engine.train import train

    cfg = build_config(
        None,
        {**TINY, "model.conditioning": "none", "train.epochs": 4, "train.warmup_epochs": 0.5,
         "run.out_dir": str(tmp_path), "run.name": "full"},
    )  # fmt: skip
    res = train(cfg)
    epochs = _epoch_rows(res["run_dir"])
    assert res["epochs_run"] == 4 == len(epochs)
    lrs = [r["lr"] for r in epochs]
    peak = cfg.train.lr
    # the schedule spans the run: decreasing after warm-up, and the last step's rate is a few
    # percent of the peak (one cosine step from 0), not the peak a cut-off run would stop at
    assert lrs == sorted(lrs, reverse=True) and lrs[0] > 0.5 * peak
    steps = epochs[-1]["step"]
    warm = int(0.5 * steps / 4)
    expected_last = 0.5 * (1 + math.cos(math.pi * (steps - 1 - warm) / (steps - warm))) * peak
    assert lrs[-1] == pytest.approx(expected_last, rel=1e-6) and lrs[-1] < 0.2 * peak
    assert 0 <= res["best_epoch"] < 4


def test_opt_in_early_stopping_never_stops_before_min_epochs(tmp_path):
    from convitac.engine.train import train

    # patience 1 at lr 0 (val never improves after epoch 1) would stop after epoch 2 without a
    # minimum; min_epochs 3 keeps it to epoch 3 at least, and it stops right there
    cfg = build_config(
        None,
        {**TINY, "model.conditioning": "none", "train.epochs": 6, "train.patience": 1,
         "train.min_epochs": 3, "train.lr": 1e-12, "run.out_dir": str(tmp_path)},
    )  # fmt: skip
    res = train(cfg)
    assert res["epochs_run"] == 4  # epochs 1-3 always; epoch 4 is the patience's one epoch
    assert res["best_epoch"] == 0


def test_not_trained_is_the_first_tenth_of_the_run():
    assert not_trained(0, 40) and not_trained(3, 40) and not not_trained(4, 40)
    assert not_trained(0, 10) and not not_trained(1, 10)
    assert not_trained(0, 1)  # a one-epoch smoke run is never a result
    assert not not_trained(None, 40) and not not_trained("", "")


def _holm_by_hand(raw):
    """Holm's step-down written out: the i-th smallest of m p-values times m - i, made monotone."""
    m = len(raw)
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda i: raw[i])):
        running = max(running, min(1.0, (m - rank) * raw[i]))
        adjusted[i] = running
    return adjusted


def _study_rows():
    # 5 seeds, four variants; cec seed 0 and learned seed 1 did not train (best epoch 0 of 20)
    acc = {
        "no_cec": [0.60, 0.62, 0.58, 0.61, 0.59],
        "learned": [0.64, 0.60, 0.63, 0.66, 0.62],
        "random_frozen": [0.61, 0.64, 0.60, 0.60, 0.63],
        "cec": [0.66, 0.65, 0.64, 0.69, 0.62],
    }
    rows = []
    for v, accs in acc.items():
        for s, a in enumerate(accs):
            best = 0 if (v, s) in (("cec", 0), ("learned", 1)) else 9
            rows.append(
                {"seed": s, "variant": v, "val_accuracy": a + 0.01, "test_accuracy": a,
                 "val_macro_f1": a, "test_macro_f1": a, "wall_s": 1.0, "params_mib": 1.0,
                 "best_epoch": best, "epochs_run": 20}
            )  # fmt: skip
    return acc, rows


def test_study_holm_family_is_its_hypotheses_checked_by_hand():
    from convitac.experiments.study import (
        format_summary,
        hypotheses_for,
        hypothesis_tests,
        summarize,
    )

    acc, rows = _study_rows()
    variants = list(acc)
    family = hypotheses_for(variants, "no_cec")
    assert family == [("cec", "no_cec"), ("cec", "learned"), ("cec", "random_frozen")]
    raw = [stats.ttest_rel(acc[a], acc[b]).pvalue for a, b in family]
    adjusted = _holm_by_hand(raw)
    found = hypothesis_tests(rows, family)
    assert [h["holm"] for h in found] == pytest.approx(adjusted)
    assert [h["test"].p for h in found] == pytest.approx(raw)
    t_needed = stats.t.ppf(1 - 0.05 / 6, 4)
    assert all(h["t_needed"] == pytest.approx(t_needed) and h["m"] == 3 for h in found)
    # Holm's steps by hand: the r-th smallest raw p faces 0.05 / (m - r + 1)
    rank = {i: r + 1 for r, i in enumerate(sorted(range(3), key=lambda i: raw[i]))}
    assert [h["step"] for h in found] == [rank[0], rank[1], rank[2]]
    bars = [stats.t.ppf(1 - 0.05 / (2 * (3 - rank[i] + 1)), 4) for i in range(3)]
    assert [h["t_step"] for h in found] == pytest.approx(bars)
    d = [a - b for a, b in zip(acc["cec"], acc["no_cec"], strict=True)]
    t = (sum(d) / 5) / (stats.tstd(d) / math.sqrt(5))
    assert found[0]["t"] == pytest.approx(t)

    text = format_summary(summarize(rows, variants, "no_cec"), rows, "no_cec", None, family)
    line = next(x for x in text.splitlines() if x.startswith("| cec - no_cec |"))
    assert f"| {t:.2f} | {rank[0]} of 3 | {bars[0]:.2f} |" in line
    p_holm = adjusted[0]
    assert (f"{p_holm:.3f}" if p_holm >= 0.001 else "<0.001") in line.split("|")[10]
    assert f"Holm's first step at 0.05 needs |t| > {t_needed:.2f}" in text
    assert f"the last step's is {stats.t.ppf(1 - 0.05 / 2, 4):.2f}" in text
    # the comparisons to the reference are descriptive (raw p only): learned - no_cec is no
    # hypothesis and has no Holm column
    assert not any(x.startswith("| learned - no_cec |") for x in text.splitlines())
    # the two cells that did not train: counted, marked per seed, never silent
    assert "**2 of 20 cells did not train**" in text
    assert "| 0 | 0.600 (10/20) | 0.640 (10/20) | 0.610 (10/20) | 0.660 (1/20) † |" in text
    cec = next(x for x in text.splitlines() if x.startswith("| cec | 5 |"))
    assert "| 1/5 |" in cec


def test_study_hypotheses_option_names_others_and_rejects_strangers():
    from convitac.experiments.study import hypotheses_for

    v = ["no_cec", "cec", "cec_cheap"]
    assert hypotheses_for(v, "no_cec") == [("cec", "no_cec"), ("cec_cheap", "cec")]
    assert hypotheses_for(v, "no_cec", ["cec_cheap-no_cec"]) == [("cec_cheap", "no_cec")]
    assert hypotheses_for(["a", "b-c", "c"], "a", ["b-c-a"]) == [("b-c", "a")]
    with pytest.raises(ValueError, match="two different variants"):
        hypotheses_for(v, "no_cec", ["cec-learned"])
    assert hypotheses_for(["x", "y", "z"], "x") == [("y", "x"), ("z", "x")]  # no default present


def test_holm_threshold_by_hand():
    assert holm_threshold(3, 11) == pytest.approx(14.78, abs=0.01)  # the issue's |t| > 14.8
    assert holm_threshold(5, 3) == pytest.approx(stats.t.ppf(1 - 0.05 / 6, 4))
    assert holm_threshold(1, 3) == math.inf
    # a later step's bar is lower: the 5th of 6 faces 0.05 / 2, the last 0.05
    assert holm_threshold(5, 6, step=5) == pytest.approx(stats.t.ppf(1 - 0.05 / 4, 4))
    assert holm_threshold(5, 6, step=6) == pytest.approx(stats.t.ppf(0.975, 4))
    with pytest.raises(ValueError, match="Holm step must be in 1..6, got 7"):
        holm_threshold(5, 6, step=7)


TABLE = {
    "title": "Families",
    "reference": "R",
    "columns": {"synthetic": [{"task": "material"}]},
    "rows": [
        {"name": "R", "model": "convitac"},
        {"name": "A", "model": "ssvtp"},
        {"name": "A0", "model": "ssvtp", "overrides": {"probe.trunk": "random"}},
        {"name": "B", "model": "mvitac"},
        {"name": "B0", "model": "mvitac", "overrides": {"probe.trunk": "random"}},
    ],
    "pairs": [["A", "A0"], ["B", "B0"], ["R", "A"]],
}


def _table_rows():
    acc = {
        "R": [0.70, 0.72, 0.69],
        "A": [0.60, 0.66, 0.61],
        "A0": [0.40, 0.43, 0.44],
        "B": [0.65, 0.63, 0.62],
        "B0": [0.40, 0.43, 0.44],  # one control computed twice: identical on every seed
    }
    rows = []
    for name, accs in acc.items():
        for s, a in enumerate(accs):
            best = 1 if (name, s) == ("A", 2) else 20
            rows.append(
                {"row": name, "column": "material", "seed": s, "test_accuracy": a,
                 "val_accuracy": a, "test_macro_f1": a, "test_chance": 0.125,
                 "best_epoch": best, "epochs_run": 40, "best_test_over_epochs": None}
            )  # fmt: skip
    return acc, rows


def test_table_family_each_comparison_once_and_a_repeated_control_once():
    from convitac.experiments.tables import format_table, summarize_table

    acc, rows = _table_rows()
    summary = summarize_table(TABLE, rows, "synthetic")
    assert summary["alias"]["material"] == {"B0": "A0"}
    # the family: A - R, A0 - R, B - R (B0 - R is A0 - R), A - A0, B - A0 (B - B0 read with its
    # first row); R - A is A - R: five comparisons, each once
    family = [("A", "R"), ("A0", "R"), ("B", "R"), ("A", "A0"), ("B", "A0")]
    raw = [stats.ttest_rel(acc[a], acc[b]).pvalue for a, b in family]
    adjusted = _holm_by_hand(raw)
    got = [summary["cells"][a, "material"]["holm"] for a, _ in family[:3]]
    got += [summary["pairs"][a, b, "material"]["holm"] for a, b in family[3:]]
    assert got == pytest.approx(adjusted)
    assert summary["family"]["material"]["m"] == 5
    assert summary["family"]["material"]["t_needed"] == pytest.approx(stats.t.ppf(1 - 0.005, 2))
    assert "holm" not in summary["cells"]["B0", "material"]
    assert ("R", "A", "material") not in summary["pairs"]

    md = format_table(TABLE, summary, "synthetic", "demo", [0, 1, 2])
    assert "| B0 | = A0 |" in md and "= A0 (counted once)" in md
    assert "m = 5, |t| > " + f"{stats.t.ppf(1 - 0.005, 2):.2f}" in md
    # A's seed 2 stopped improving at epoch 2 of 40: marked in the mean, listed per seed
    assert "| A | 62.3 ± 3.2 †1/3 |" in md
    assert "| A | 21/40, 21/40, 2/40 † |" in md
    assert "**1 of 15 cells did not train**" in md


def test_table_plot_hatches_cells_that_did_not_train(tmp_path, monkeypatch):
    from matplotlib.patches import Rectangle

    from convitac.experiments.tables import plot_table, summarize_table

    hatches = []
    original = Rectangle.set_hatch
    monkeypatch.setattr(
        Rectangle, "set_hatch", lambda self, h: (hatches.append(h), original(self, h))[1]
    )
    _, rows = _table_rows()
    summary = summarize_table(TABLE, rows, "synthetic")
    path = plot_table(TABLE, summary, "synthetic", tmp_path / "t.png")
    assert path.stat().st_size > 0
    ours = [h for h in hatches if h is not None]  # matplotlib itself sets None at construction
    assert ours == ["", "xx", "", "", ""]  # one bar per row; only A has an untrained seed
