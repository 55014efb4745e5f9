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


# ---- every config check before any data --------------------------------------------------------
T = ["--synthetic.num_samples", "64", "--synthetic.num_objects", "24", "--data.image_size", "32",
     "--data.vision_frames", "2", "--data.touch_frames", "2", "--model.name", "test_convitac",
     "--model.conditioning", "none", "--train.epochs", "1", "--run.progress", "false"]  # fmt: skip
CEC = ["--model.conditioning", "both", "--contrastive.encoder", "test_vit"]

BEFORE_DATA = [
    (["--run.seed", "-1"], "run.seed must be in [0, 4294967295], got -1"),
    (["--data.split_seed", "-3"], "data.split_seed must be in [0, 4294967295]"),
    (["--model.touch_offset", "-1"], "model.touch_offset must be >= 0, got -1"),
    (["--model.cec_image_size", "30"], "--model.cec_image_size 30 is not a multiple"),
    (["--synthetic.world", "sim", "--synthetic.version", "2"], "synthetic.version 2 applies to"),
    (["--synthetic.feel_strength", "3"], "synthetic.feel_strength 3.0 applies to the sim world"),
    (CEC, "conditioning 'both' needs a Stage-1 contrastive encoder"),
    (["--model.embed_dim", "7"], "--model.embed_dim 7 must be divisible by the attention heads"),
    (["--model.kwargs", "{bogus: 1}"], "takes no argument 'bogus'"),
    (["--run.strategy", "ddp_spawn"], "ddp_spawn is refused"),
    ([*CEC, "--model.conditioning_source", "learned", "--model.cec_attend", "per_modality",
      "--model.fusion", "add"], "per_modality needs --model.fusion concat"),
    (["--train.epochs", "0"], "train.epochs must be >= 1"),
]  # fmt: skip


@pytest.fixture
def no_data(monkeypatch):
    """Any world generated or dataset read fails the test: a refusal must come before them."""

    def boom(*a, **k):
        raise AssertionError("data was generated or read before the config was checked")

    # class attributes only: a module imported during the test that binds a patched function by
    # name would keep it after the test
    from convitac.data.formats.folder import FolderDataset
    from convitac.data.worlds.procedural import SyntheticWorld

    monkeypatch.setattr(SyntheticWorld, "generate", boom)
    monkeypatch.setattr(FolderDataset, "__init__", boom)


@pytest.mark.parametrize(
    ("extra", "message"), BEFORE_DATA, ids=[" ".join(c[0]) for c in BEFORE_DATA]
)
def test_train_refuses_before_any_data(tmp_path, capsys, no_data, extra, message):
    assert main(["train", *T, "--run.out_dir", str(tmp_path), "--run.name", "x", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and message in err
    assert not (tmp_path / "x").exists()


def test_pretrain_refuses_a_bad_encoder_before_any_data(tmp_path, capsys, no_data):
    args = ["pretrain", *T, "--contrastive.encoder", "test_vit", "--model.token_grid", "9",
            "--run.out_dir", str(tmp_path), "--run.name", "p"]  # fmt: skip
    assert main(args) == 2
    assert "token_grid 9 exceeds" in capsys.readouterr().err
    assert main([*args[:-4], "--run.seed", "-2", *args[-4:]]) == 2
    assert "run.seed must be in [0, 4294967295], got -2" in capsys.readouterr().err


def test_a_studys_bad_cell_is_refused_before_its_stage1_trains(
    tmp_path, capsys, no_data, monkeypatch
):
    def trained(*a, **k):
        raise AssertionError("Stage 1 trained before the cells were checked")

    monkeypatch.setattr("convitac.engine.pretrain.pretrain", trained)
    code = main(["study", "--variants", "cec", "wide:model.embed_dim=7", "--seeds", "0", *TINY,
                 "--out", str(tmp_path / "s")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "wide" in err and "--model.embed_dim 7 must be divisible" in err


@pytest.mark.parametrize("command", [["study", "--variants", "no_cec"], ["tables", "--table", "5"],
                                     ["tune", "--space", "convitac_no_cec"]])  # fmt: skip
def test_negative_seeds_are_refused_by_the_parser(tmp_path, capsys, command):
    with pytest.raises(SystemExit) as e:
        main([*command, "--seeds", "-1", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert "expected a seed: an integer from 0 to 4294967295, got -1" in capsys.readouterr().err


# ---- explain: refusals with the value named -----------------------------------------------------
def test_explain_compare_refuses_a_model_of_other_data(tmp_path, capsys):
    def trained(name, *extra):
        out = ["--run.out_dir", str(tmp_path), "--run.name", name]
        assert main(["train", *T, *out, *extra]) == 0
        return str(tmp_path / name)

    a = trained("a")
    other_world = trained("b", "--synthetic.noise", "0.1")
    other_classes = trained("c", "--synthetic.num_materials", "12", "--synthetic.num_objects", "36")
    capsys.readouterr()
    ex = ["--n", "2", "--out", str(tmp_path / "ex")]
    assert main(["explain", a, "--compare", other_world, *ex]) == 2
    err = capsys.readouterr().err
    assert "trained on other data" in err and "synthetic.noise: 0.03 against 0.1" in err
    assert main(["explain", a, "--compare", other_classes, *ex]) == 2
    assert "its classes" in capsys.readouterr().err
    assert not (tmp_path / "ex").exists()


def test_explain_without_its_extra_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pytorch_grad_cam", None)  # import raises ImportError
    assert main(["explain", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "convitac[explain]" in err and "\n" not in err


@pytest.mark.parametrize("value", ["-1", "0", "nan", "2"])
def test_explain_contact_radius_is_a_share(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as e:
        main(["explain", str(tmp_path), "--contact-radius", value, "--out", str(tmp_path / "x")])
    assert (
        e.value.code == 2 and f"expected a number in (0, 1], got {value}" in capsys.readouterr().err
    )


# ---- a collapsed model is never silent -----------------------------------------------------------
def test_collapse_warning_names_the_class_and_the_learning_rate():
    from convitac.engine.evaluate import collapse_warning

    one_column = [[3, 0, 0], [2, 0, 0], [4, 0, 0]]
    text = collapse_warning(one_column, ["a", "b", "c"], "test", 1e8)
    assert "predicts 'a' for every test sample (9 of 9, 3 classes present)" in text
    assert "learning rate (train.lr 1e+08)" in text
    assert collapse_warning([[3, 1], [0, 2]], None, "val") is None  # two classes predicted
    assert collapse_warning([[3, 0], [0, 0]], None, "val") is None  # one class present: fine


def test_training_and_eval_say_when_every_prediction_is_one_class(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path), "--run.name", "x"]
    code = main(["train", *T, *out, "--train.lr", "1e8", "--train.grad_clip", "1.0"])
    text = capsys.readouterr().out
    assert code == 0  # clipped, it does not diverge: it collapses, exit 0, and says so
    assert "collapsed to one class" in text and "train.lr 1e+08" in text
    assert main(["eval", str(tmp_path / "x")]) == 0
    assert "collapsed to one class" in capsys.readouterr().out


# ---- predict: refusals before the model loads (no model exists at these paths) -----------------
@pytest.mark.parametrize(("argv", "message"), [
    (["--vision", "v.png", "--touch", "t.png", "--labels", "l.csv"],
     "--labels l.csv goes with --vision-video/--touch-video"),
    (["--manifest", "m.csv", "--labels", "l.csv"], "with --manifest (its label column)"),
    (["--vision", "v.png", "--touch", "t.png", "--video", "o.mp4"], "it goes with --live"),
    (["--live", "--vision-source", "cam.mp4", "--touch-source", "./cam.mp4"],
     "--vision-source and --touch-source are one source"),
])  # fmt: skip
def test_predict_refuses_inputs_it_would_ignore_before_loading(tmp_path, capsys, argv, message):
    (tmp_path / "cam.mp4").write_bytes(b"")
    import os

    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        code = main(["predict", str(tmp_path / "no-model"), *argv])
    finally:
        os.chdir(here)
    err = capsys.readouterr().err
    assert code == 2 and message in err and "no-model" not in err


def test_predict_live_video_beneath_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    code = main(["predict", str(tmp_path / "no-model"), "--live", "--vision-source", "0",
                 "--touch-source", "1", "--video", str(tmp_path / "f" / "o.mp4")])  # fmt: skip
    assert code == 2 and "--video" in capsys.readouterr().err


def test_predict_show_is_a_count(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["predict", str(tmp_path), "--show", "-1"])
    assert e.value.code == 2 and "expected an integer >= 0, got -1" in capsys.readouterr().err
