"""Hardening 4: no hang and no traceback on the README's own commands, and the checks that come
before any work."""

import csv
import subprocess
import sys

import pytest

from convitac.cli import main
from convitac.experiments.results import column_type, read_rows

TINY = ["--synthetic.num_samples", "96", "--synthetic.num_objects", "24", "--data.image_size", "32",
        "--data.vision_frames", "2", "--data.touch_frames", "2", "--model.name", "test_convitac",
        "--contrastive.encoder", "test_vit", "--contrastive.epochs", "1", "--train.epochs", "1",
        "--run.progress", "false"]  # fmt: skip


@pytest.mark.parametrize("command", ["study", "tables", "tune"])
def test_a_distributed_cell_is_refused_before_a_second_process_starts(tmp_path, command):
    """The README's shape of the hang: ``--run.devices 2 --run.strategy ddp`` on CPU (gloo) would
    start a second process that reruns the whole command. It is refused at once, in this one
    process: exit 2, the value and the fix named, nothing written. (The timeout only turns a
    hang into a failure; it asserts no speed.)"""
    args = {
        "study": ["study", "--variants", "no_cec", "--seeds", "0"],
        "tables": ["tables", "--table", "5", "--seeds", "0"],
        "tune": ["tune", "--space", "convitac_no_cec", "--trials", "1"],
    }[command]
    out = tmp_path / "out"
    p = subprocess.run(
        [sys.executable, "-m", "convitac", *args, *TINY, "--run.devices", "2",
         "--run.strategy", "ddp", "--accelerator", "cpu", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert "--run.devices 2" in p.stderr and "--jobs N" in p.stderr
    assert "convitac train --run.devices 2" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


def test_a_study_under_a_distributed_launcher_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["study", "--variants", "no_cec", "--seeds", "0", *TINY,
                 "--out", str(tmp_path / "s")]) == 2  # fmt: skip
    assert "WORLD_SIZE=2" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_the_results_reader_keeps_each_columns_type(tmp_path):
    path = tmp_path / "r.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["seed", "variant", "acc", "not_trained", "stage1_not_trained", "cell", "note"])
        w.writerow([0, "cec", 0.5, False, True, "0123", "a"])
        w.writerow([1, "no_cec", "nan", True, "", "ab12", "1"])
    rows = read_rows(path)
    assert rows[0] == {"seed": 0, "variant": "cec", "acc": 0.5, "not_trained": False,
                       "stage1_not_trained": True, "cell": "0123", "note": "a"}  # fmt: skip
    assert rows[1]["stage1_not_trained"] is None and rows[1]["not_trained"] is True
    assert rows[1]["acc"] != rows[1]["acc"]  # nan stays a float
    assert rows[1]["note"] == "1"  # a column with text in it stays text in every row
    assert column_type(["1", "2"]) is int and column_type(["1", "2.5"]) is float
    assert column_type(["True", ""]) is bool and column_type([]) is str


def test_explain_on_a_study_with_marked_stage1_cells(tmp_path, capsys):
    """Row (f)'s command on a study whose Stage 1 is marked "not trained" (the mark set in its
    results as a real untrained Stage 1 writes it): no "could not convert string to float"."""
    study = tmp_path / "study"
    assert main(["study", "--variants", "no_cec", "cec", "--seeds", "0", *TINY,
                 "--out", str(study)]) == 0  # fmt: skip
    rows = list(csv.DictReader((study / "results.csv").open()))
    for r in rows:
        if r["variant"] == "cec":
            r["stage1_not_trained"] = "True"
    with (study / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    capsys.readouterr()
    code = main(["explain", str(study), "--variants", "no_cec", "cec", "--n", "2",
                 "--out", str(tmp_path / "ex")])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "ex" / "scores_over_seeds.csv").is_file()
