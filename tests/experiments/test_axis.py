"""The shared-information axis across studies (convitac.experiments.axis)."""

from __future__ import annotations

import csv
import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

from convitac.config import build_config
from convitac.errors import UserError
from convitac.experiments.axis import check_levels, combine, read_level, stage1_by_level
from convitac.experiments.stats import holm, paired
from convitac.experiments.study import COLUMNS, VARIANTS

ROOT = Path(__file__).resolve().parents[2]
NAMES = ["no_cec", "random_frozen", "learned", "cec"]
HYPS = ["cec - no_cec", "cec - learned", "cec - random_frozen"]

# test accuracy per (level, fraction, variant), one value per seed 0, 1, 2: cec's gain grows with
# the shared bits
ACC = {
    ("block", 1.0): {"no_cec": [0.60, 0.62, 0.58], "random_frozen": [0.61, 0.60, 0.59],
                     "learned": [0.60, 0.61, 0.60], "cec": [0.61, 0.60, 0.60]},
    ("most", 1.0): {"no_cec": [0.60, 0.62, 0.58], "random_frozen": [0.61, 0.60, 0.59],
                    "learned": [0.60, 0.61, 0.60], "cec": [0.70, 0.74, 0.69]},
    ("block", 0.1): {"no_cec": [0.30, 0.31, 0.29], "random_frozen": [0.30, 0.30, 0.30],
                     "learned": [0.31, 0.29, 0.30], "cec": [0.30, 0.32, 0.30]},
    ("most", 0.1): {"no_cec": [0.30, 0.31, 0.29], "random_frozen": [0.30, 0.30, 0.30],
                    "learned": [0.31, 0.29, 0.30], "cec": [0.45, 0.50, 0.41]},
}  # fmt: skip
ACC |= {("none", f): ACC["block", f] for f in (1.0, 0.1)}


def _study(root: Path, level: str, config: dict | None = None, meta: dict | None = None,
           drop=lambda v, f, s: False) -> Path:  # fmt: skip
    """A study folder as `convitac study` writes it: study.json with the whole resolved config
    of the `study` preset, results.csv with its cells in shuffled order."""
    out = root / level
    out.mkdir(parents=True)
    cfg = build_config("study", {"synthetic.shared": level, **(config or {})}).to_dict()
    record = {
        "variants": {v: VARIANTS[v] for v in NAMES}, "seeds": [0, 1, 2],
        "label_fractions": [1.0, 0.1], "data_sizes": [], "tuned": None, "hypotheses": HYPS,
        "config": cfg, **(meta or {}),
    }  # fmt: skip
    (out / "study.json").write_text(json.dumps(record))
    rows = []
    for (lv, f), accs in ACC.items():
        if lv != level:
            continue
        for v, vals in accs.items():
            for seed, a in enumerate(vals):
                if drop(v, f, seed):
                    continue
                row = {"seed": seed, "variant": v, "label_fraction": f, "test_accuracy": a,
                       "best_epoch": 0 if (v, seed) == ("learned", 2) else 20, "epochs_run": 60}  # fmt: skip
                if v == "cec":  # its Stage-1 encoder, one per seed, shared by both fractions
                    row |= {
                        "stage1_val_perm_p": 0.5 if level == "block" else 0.001,
                        "stage1_val_captured": 0.8 + 0.01 * seed if level == "most" else 0.05,
                        "stage1_val_label_captured": 0.3,
                        "stage1_val_nt_xent": 7.2 - 0.08 * seed,
                        "stage1_val_nt_xent_chance": 8.0,
                        "stage1_transductive": False,
                    }
                    if level == "none":  # no ceiling; a label "share" of rounding errors
                        row |= {"stage1_val_captured": "", "stage1_val_label_captured": 1714195.6}
                rows.append(row)
    random.Random(0).shuffle(rows)
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return out


def test_combine_pairs_each_level_by_seed_and_holms_the_whole_family(tmp_path: Path) -> None:
    dirs = [_study(tmp_path, "most"), _study(tmp_path, "block")]
    res = combine(dirs, tmp_path / "axis")
    decided = res["decided"]
    assert res["hypotheses"] == [("cec", "no_cec"), ("cec", "learned"), ("cec", "random_frozen")]
    # 2 levels x 2 fractions x 3 hypotheses, ordered by shared bits (block 1 bit, most 2)
    assert len(decided) == 12
    assert [r["level"] for r in decided[:6]] == ["block"] * 6
    assert decided[0]["shared_bits"] == pytest.approx(1.0)
    assert decided[6]["shared_bits"] == pytest.approx(2.0)
    for r in decided:
        a, b = r["hypothesis"].split("-")
        acc = ACC[r["level"], r["label_fraction"]]
        ref = paired(acc[a], acc[b])
        assert r["mean"] == pytest.approx(ref.mean) and r["p"] == pytest.approx(ref.p)
        assert r["seeds"] == 3 and r["missing"] == ""
    assert [r["holm_p"] for r in decided] == pytest.approx(holm([r["p"] for r in decided]))
    most = next(r for r in decided if r["level"] == "most" and r["hypothesis"] == "cec-no_cec"
                and r["label_fraction"] == 1.0)  # fmt: skip
    assert most["diffs"] == pytest.approx({0: 0.10, 1: 0.12, 2: 0.11})
    md = res["files"]["md"].read_text()
    assert (
        "| most | 2.00 | cec | 3 | 3 of 3 | 11.0% (10.0% to 12.0%) | 0.81 (0.80 to 0.82) | "
        "0.30 (0.30 to 0.30) |" in md
    )
    assert "| block | 1.00 | cec | 3 | 0 of 3 |" in md
    assert "over all 12 tested together" in md
    assert "0.603 ± 0.006 (0,1,2) † 1" in md  # learned's seed 2 peaked in epoch 0: marked
    with res["files"]["csv"].open() as fh:
        assert len(list(csv.DictReader(fh))) == 12
    assert res["files"]["png"].stat().st_size > 10_000


def test_a_level_that_shares_nothing_gives_stage_1s_mark_and_loss_but_no_share(
    tmp_path: Path,
) -> None:
    """At `none` the ceiling is chance: the encoders' permutation p and loss below chance are
    read (they align on the press both frames show), no share of a ceiling is, and the rounding-
    error label share of rows stored before that was caught stays out of the table and plot."""
    dirs = [_study(tmp_path, lv) for lv in ("none", "block", "most")]
    res = combine(dirs, tmp_path / "axis")
    none = stage1_by_level(read_level(dirs[0]))["cec"]
    assert none["p"] == [0.001] * 3 and none["nt_xent"] == [] and none["label"] == []
    assert none["below"] == pytest.approx([0.1, 0.11, 0.12])
    md = res["files"]["md"].read_text()
    assert (
        "| none | 0.00 | cec | 3 | 3 of 3 | 11.0% (10.0% to 12.0%) | no ceiling (nothing shared) "
        "| no ceiling |" in md
    )
    assert "1714195" not in md and len(res["decided"]) == 18
    assert res["files"]["png"].stat().st_size > 10_000


def test_pairs_by_seed_not_position_and_lists_what_a_level_lacks(tmp_path: Path) -> None:
    # no_cec lacks seed 0 at most; learned is missing at block entirely
    most = _study(tmp_path, "most", drop=lambda v, f, s: v == "no_cec" and s == 0)
    block = _study(tmp_path, "block", drop=lambda v, f, s: v == "learned")
    decided = combine([most, block], tmp_path / "axis")["decided"]
    r = next(r for r in decided if r["level"] == "most" and r["hypothesis"] == "cec-no_cec"
             and r["label_fraction"] == 1.0)  # fmt: skip
    assert r["seeds"] == 2 and r["diffs"] == pytest.approx({1: 0.12, 2: 0.11})
    gone = [r for r in decided if r["missing"]]
    assert [(r["level"], r["hypothesis"]) for r in gone] == [("block", "cec-learned")] * 2
    assert all(r["holm_p"] != r["holm_p"] for r in gone)  # nan: in no family
    tested = [r for r in decided if not r["missing"]]
    assert [r["holm_p"] for r in tested] == pytest.approx(holm([r["p"] for r in tested]))
    md = (tmp_path / "axis" / "axis.md").read_text()
    assert "| block | 1.00 | 100% | cec-learned | 0 | not run: learned |" in md
    assert "over all 10 tested together" in md


def test_stage1_counts_one_encoder_per_seed_and_variant(tmp_path: Path) -> None:
    lv = read_level(_study(tmp_path, "most"))
    s1 = stage1_by_level(lv)  # cec has two fractions per seed: still 3 encoders
    assert list(s1) == ["cec"]
    assert s1["cec"]["seeds"] == [0, 1, 2]
    assert s1["cec"]["nt_xent"] == pytest.approx([0.80, 0.81, 0.82])
    assert s1["cec"]["transductive"] is False


def test_levels_must_differ_in_shared_only(tmp_path: Path) -> None:
    a = read_level(_study(tmp_path / "a", "block"))
    # what only places or paces a run, or is set per seed, is not part of a level
    placed = {"run.threads": 1, "run.out_dir": "elsewhere", "synthetic.workers": 2}
    check_levels([a, read_level(_study(tmp_path / "ok", "most", placed))])
    b = read_level(_study(tmp_path / "b", "most", {"train.epochs": 9}))
    with pytest.raises(UserError, match=r"differ in train\.epochs \(9 vs 60\)"):
        check_levels([a, b])
    other = {
        "variants": {**{v: VARIANTS[v] for v in NAMES}, "cec": {"model.conditioning": "vision"}}
    }
    c = read_level(_study(tmp_path / "c", "most", meta=other))
    with pytest.raises(UserError, match="differ in their variants"):
        check_levels([a, c])
    d = read_level(_study(tmp_path / "d", "most", meta={"label_fractions": [1.0]}))
    with pytest.raises(UserError, match="differ in their label fractions"):
        check_levels([a, d])
    with pytest.raises(UserError, match="level 'block' twice"):
        check_levels([a, read_level(_study(tmp_path / "e", "block"))])
    with pytest.raises(UserError, match="at least two levels"):
        check_levels([a])


def test_read_level_refuses_what_is_not_one_world_at_one_level(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"study\.json: not found"):
        read_level(tmp_path)
    d = _study(tmp_path, "block", {"data.dataset": "touch_and_go", "data.root": str(tmp_path)})
    with pytest.raises(UserError, match="data.dataset is 'touch_and_go'"):
        read_level(d)
    s = _study(tmp_path / "s", "most", meta={"data_sizes": [800, 3200]})
    with pytest.raises(UserError, match=r"a data-scaling study \(--data-sizes \[800, 3200\]\)"):
        read_level(s)


def test_hypotheses_are_parsed_as_the_study_parses_them(tmp_path: Path) -> None:
    dirs = [_study(tmp_path, "block"), _study(tmp_path, "most")]
    got = combine(dirs, tmp_path / "o", ["cec:no_cec"])["hypotheses"]
    assert got == [("cec", "no_cec")]
    with pytest.raises(UserError, match="lists a comparison twice"):
        combine(dirs, tmp_path / "o", ["cec-no_cec", "cec-no_cec"])
    with pytest.raises(UserError, match="'cec-lerned': expected A-B"):
        combine(dirs, tmp_path / "o", ["cec-lerned"])
    other = _study(tmp_path / "x", "most", meta={"hypotheses": ["cec - no_cec"]})
    with pytest.raises(UserError, match="declared other hypotheses"):
        combine([dirs[0], other], tmp_path / "o")


def test_script_writes_the_tables_and_names_a_bad_hypothesis(tmp_path: Path) -> None:
    dirs = [str(_study(tmp_path, "block")), str(_study(tmp_path, "most"))]
    script = str(ROOT / "benchmarks" / "shared_axis.py")
    ok = subprocess.run(
        [sys.executable, script, *dirs, "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert "CEC along the shared-information axis" in ok.stdout
    bad = subprocess.run(
        [sys.executable, script, *dirs, "--out", str(tmp_path / "o"), "--hypotheses", "cec"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert bad.returncode == 2 and "hypothesis 'cec': expected A-B" in bad.stderr


def test_label_fractions_read_every_level_at_the_shares_all_have(tmp_path: Path) -> None:
    full = _study(tmp_path, "block")
    part = _study(tmp_path / "p", "most", meta={"label_fractions": [0.1]},
                  drop=lambda v, f, s: f == 1.0)  # fmt: skip
    with pytest.raises(UserError, match="differ in their label fractions"):
        combine([full, part], tmp_path / "o")
    got = combine([full, part], tmp_path / "o", label_fractions=[0.1])
    assert {r["label_fraction"] for r in got["decided"]} == {0.1}
    # the family is the one share's: 3 hypotheses x 2 levels, Holm over those 6 only
    assert len(got["decided"]) == 6
    most = {r["hypothesis"]: r for r in got["decided"] if r["level"] == "most"}
    diff = [
        c - n for c, n in zip(ACC[("most", 0.1)]["cec"], ACC[("most", 0.1)]["no_cec"], strict=True)
    ]
    assert most["cec-no_cec"]["mean"] == pytest.approx(sum(diff) / 3)
    with pytest.raises(UserError, match=r"no label fraction \[1\.0\] \(its study ran \[0\.1\]\)"):
        combine([full, part], tmp_path / "o", label_fractions=[1.0])
