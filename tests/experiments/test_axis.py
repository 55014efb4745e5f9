"""The shared-information axis across studies (convitac.experiments.axis)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from convitac.errors import UserError
from convitac.experiments.axis import check_levels, combine, read_level, stage1_by_level
from convitac.experiments.stats import holm, paired
from convitac.experiments.study import COLUMNS

ROOT = Path(__file__).resolve().parents[2]

# test accuracy per (level, fraction, variant, seed): cec's gain grows with the shared bits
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


def _study(root: Path, level: str, extra: dict | None = None) -> Path:
    out = root / level
    out.mkdir(parents=True)
    cfg = {
        "data": {"dataset": "synthetic", "task": "material"},
        "synthetic": {"shared": level, "num_materials": 8, "num_samples": 600},
        "train": {"epochs": 5},
        "run": {"out_dir": str(out / "runs")},
    }
    for key, value in (extra or {}).items():
        section, name = key.split(".")
        cfg[section][name] = value
    variants = ["no_cec", "random_frozen", "learned", "cec"]
    (out / "study.json").write_text(
        json.dumps({"config": cfg, "variants": {v: {} for v in variants}})
    )
    rows = []
    for (lv, f), accs in ACC.items():
        if lv != level:
            continue
        for v, vals in accs.items():
            for seed, a in enumerate(vals):
                row = {"seed": seed, "variant": v, "label_fraction": f, "test_accuracy": a}
                if v == "cec":  # its Stage-1 encoder, one per seed, shared by both fractions
                    row |= {
                        "stage1_val_perm_p": 0.001,
                        "stage1_val_captured": 0.8 + 0.01 * seed if level == "most" else 0.05,
                        "stage1_val_label_captured": 0.3,
                        "stage1_transductive": False,
                    }
                rows.append(row)
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return out


def test_combine_pairs_each_level_by_seed_and_holms_the_whole_family(tmp_path: Path) -> None:
    dirs = [_study(tmp_path, "most"), _study(tmp_path, "block")]
    res = combine(dirs, tmp_path / "axis")
    decided = res["decided"]
    # 2 levels x 2 fractions x 3 hypotheses, ordered by shared bits (block 1 bit, most 2)
    assert len(decided) == 12
    assert [r["level"] for r in decided[:6]] == ["block"] * 6
    assert decided[0]["shared_bits"] == pytest.approx(1.0)
    assert decided[6]["shared_bits"] == pytest.approx(2.0)
    for r in decided:
        a, b = r["hypothesis"].split("-")
        ref = paired(
            ACC[r["level"], r["label_fraction"]][a], ACC[r["level"], r["label_fraction"]][b]
        )
        assert r["mean"] == pytest.approx(ref.mean)
        assert r["p"] == pytest.approx(ref.p)
        assert r["seeds"] == 3
    expected = holm([r["p"] for r in decided])
    assert [r["holm_p"] for r in decided] == pytest.approx(expected)
    most = next(r for r in decided if r["level"] == "most" and r["hypothesis"] == "cec-no_cec"
                and r["label_fraction"] == 1.0)  # fmt: skip
    assert most["mean"] == pytest.approx(0.11)
    assert most["diffs"] == pytest.approx({0: 0.10, 1: 0.12, 2: 0.11})
    md = res["files"]["md"].read_text()
    assert "| most | 2.00 | inductive | 0.81 (0.80 to 0.82) | 0.30 (0.30 to 0.30) | 3 |" in md
    assert "over all 12 together" in md
    with res["files"]["csv"].open() as fh:
        assert len(list(csv.DictReader(fh))) == 12
    assert res["files"]["png"].stat().st_size > 10_000


def test_stage1_counts_one_encoder_per_seed_and_kind(tmp_path: Path) -> None:
    lv = read_level(_study(tmp_path, "most"))
    s1 = stage1_by_level(lv)  # cec has two fractions per seed: still 3 encoders
    assert [s for s, _ in s1["inductive nt_xent"]] == [0, 1, 2]
    assert "transductive nt_xent" not in s1


def test_levels_must_differ_in_shared_only(tmp_path: Path) -> None:
    a = read_level(_study(tmp_path / "a", "block"))
    b = read_level(_study(tmp_path / "b", "most", {"train.epochs": 9}))
    with pytest.raises(UserError, match=r"differ in train\.epochs \(9 vs 5\)"):
        check_levels([a, b])
    with pytest.raises(UserError, match="level 'block' twice"):
        check_levels([a, read_level(_study(tmp_path / "c", "block"))])
    with pytest.raises(UserError, match="at least two levels"):
        check_levels([a])


def test_read_level_names_the_missing_file_and_refuses_real_data(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"study\.json: not found"):
        read_level(tmp_path)
    d = _study(tmp_path, "block", {"data.dataset": "touch_and_go"})
    with pytest.raises(UserError, match="data.dataset is 'touch_and_go'"):
        read_level(d)


def test_script_writes_the_tables_and_refuses_a_bad_hypothesis(tmp_path: Path) -> None:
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
    assert bad.returncode == 2 and "'cec' is not A-B" in bad.stderr
    none = subprocess.run(
        [sys.executable, script, *dirs, "--out", str(tmp_path / "o"), "--hypotheses", "x-y"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert none.returncode == 2 and "has both variants" in none.stderr
