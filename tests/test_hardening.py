"""Issue 11, the rest: typed user errors, declared classes on the CLI, eval guards, help under a
preset, `data verify --dataset folder`, Stage 1 on a small token grid, the demo's output folder,
per-epoch lines, and what every run directory holds."""

import json
import shutil
import stat

import pytest

from convitac.cli import inspect as cli_inspect
from convitac.cli import main
from convitac.config import build_config
from convitac.engine.train import train
from convitac.errors import MissingFileError, UserError
from tests.engine.test_engine import TINY

SYNTH = [
    "--data.image_size",
    "32",
    "--synthetic.num_samples",
    "40",
    "--synthetic.num_objects",
    "24",
]
SMALL = [
    "--model.name", "test_convitac", "--model.conditioning", "none", "--train.epochs", "1",
    "--data.vision_frames", "2", "--data.touch_frames", "2", "--run.progress", "false",
]  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg = build_config(
        None,
        {**TINY, "run.out_dir": str(out), "run.name": "m", "model.conditioning": "none",
         "train.epochs": 2},
    )  # fmt: skip
    return train(cfg)["run_dir"]


# ---- one mechanism: a user error is one line and exit 2; a bug keeps its traceback ------------
def test_a_user_error_is_one_line_and_exit_2_and_debug_shows_the_traceback(tmp_path, capsys):
    bad = ["data", "synth", "--out", str(tmp_path / "w"), "--synthetic.num_materials", "5"]
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: num_materials must be one of") and "Traceback" not in err
    assert main(["--debug", *bad]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "UserError" in err and "error: num_materials" in err
    assert not (tmp_path / "w").exists()


def test_an_internal_error_is_not_flattened_into_a_message(monkeypatch):
    def broken(args, cfg):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(cli_inspect, "cmd_list", broken)
    with pytest.raises(ValueError, match="internal invariant"):
        main(["list", "models"])


def test_user_errors_are_value_errors_and_missing_files_file_not_found_errors():
    assert issubclass(UserError, ValueError)
    assert issubclass(MissingFileError, FileNotFoundError) and issubclass(
        MissingFileError, UserError
    )


def test_a_permission_or_space_problem_is_a_message_and_other_os_errors_keep_the_traceback(
    monkeypatch, capsys
):
    import errno

    def denied(args, cfg):
        raise PermissionError(errno.EACCES, "Permission denied", "/data/runs/x")

    monkeypatch.setattr(
        cli_inspect, "cmd_list", denied
    )  # (tests run as root here: chmod is no test)
    assert main(["list", "models"]) == 1
    assert capsys.readouterr().err.strip() == "error: Permission denied (/data/runs/x)"

    def other(args, cfg):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(cli_inspect, "cmd_list", other)
    with pytest.raises(OSError, match="I/O error"):
        main(["list", "models"])


# ---- labels outside the declared classes: an error before any run directory exists -----------
def test_training_on_a_label_outside_the_declared_classes_writes_nothing(tmp_path, capsys):
    world = tmp_path / "w"
    assert main(["data", "synth", "--out", str(world), *SYNTH, "--data.vision_frames", "2",
                 "--data.touch_frames", "2"]) == 0  # fmt: skip
    lines = (world / "manifest.csv").read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[1].split(",")
    cells[head.index("material")] = "99"
    (world / "manifest.csv").write_text("\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    runs = tmp_path / "runs"
    args = ["train", "--data.dataset", "folder", "--data.root", str(world), "--data.image_size",
            "32", *SMALL, "--run.out_dir", str(runs)]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "row 2: column 'material': label 99 is outside the 8 declared material classes" in err
    assert not runs.exists()


# ---- eval guards -------------------------------------------------------------------------------
def test_eval_of_a_copied_export_needs_the_data_named(trained, tmp_path, capsys):
    copy = tmp_path / "copied"
    shutil.copytree(trained / "export", copy)
    assert main(["eval", str(copy)]) == 2
    assert "has no run config.yaml beside it (a copied export?)" in capsys.readouterr().err
    given = ["--config", "demo", *[f"--{k}={v}" for k, v in TINY.items() if k.startswith(("data", "synthetic"))]]  # fmt: skip
    assert main(["eval", str(copy), *given]) == 0


def test_eval_with_another_image_size_or_frame_count_is_a_message(trained, capsys):
    assert main(["eval", str(trained / "best.ckpt"), "--data.image_size", "16"]) == 2
    err = capsys.readouterr().err
    assert "gives 2+2 frames of 16 px, but the model takes 2+2 frames of 32 px" in err
    assert main(["eval", str(trained / "best.ckpt"), "--data.touch_frames", "3"]) == 2
    assert "--data.touch_frames 2" in capsys.readouterr().err


def test_eval_json_names_what_was_scored(trained, tmp_path):
    report = json.loads((trained / "eval.json").read_text())
    assert report["task"] == "material" and report["split"] == "test"
    assert report["checkpoint"].endswith("best.ckpt")
    assert report["class_names"][0] == "ochre-ridged" and len(report["class_names"]) == 8
    assert len(report["confusion"]) == 8 and report["val"]["accuracy"] >= 0
    out = tmp_path / "e.json"
    assert main(["eval", str(trained / "export"), "--split", "val", "--out", str(out)]) == 0
    again = json.loads(out.read_text())
    assert (again["task"], again["split"], again["dataset"]) == ("material", "val", "synthetic")
    assert again["class_names"] == report["class_names"]


def test_every_run_directory_has_curves_and_a_confusion_png_with_one_file_mode(draws, tmp_path):
    cfg = build_config(None, {**TINY, "run.out_dir": str(tmp_path), "run.name": "m",
                              "model.conditioning": "none", "train.epochs": 2})  # fmt: skip
    run = train(cfg)["run_dir"]
    for name in ("curves.png", "confusion.png"):
        assert (run / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    modes = {f.relative_to(run): stat.S_IMODE(f.stat().st_mode) for f in run.rglob("*") if f.is_file()}  # fmt: skip
    assert len(set(modes.values())) == 1, modes


# ---- help, verify, Stage 1, demo, progress ----------------------------------------------------
def test_help_under_a_preset_shows_its_values_and_config_help_is_not_doubled(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--config", "demo", "--help"])
    out = capsys.readouterr().out
    assert "(default: 20, from --config demo)" in " ".join(out.split())
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: None) (default: None)" not in out and "(default: 15)" in out


def test_data_verify_checks_a_folder_and_names_a_bad_root(tmp_path, capsys):
    world = tmp_path / "w"
    assert main(["data", "synth", "--out", str(world), *SYNTH]) == 0
    capsys.readouterr()
    assert main(["data", "verify", "--dataset", "folder", "--root", str(world)]) == 0
    out = capsys.readouterr().out
    assert "40 samples" in out and "material: 8 classes" in out and "OK, no problems" in out
    text = (world / "manifest.csv").read_text().splitlines()
    (world / "manifest.csv").write_text("\n".join([*text, text[1]]) + "\n")  # a duplicate row
    assert main(["data", "verify", "--dataset", "folder", "--root", str(world)]) == 1
    assert "lists the same frames as" in capsys.readouterr().out
    assert (
        main(["data", "verify", "--dataset", "touch_and_go", "--root", str(tmp_path / "no")]) == 2
    )
    assert f"--root {tmp_path / 'no'} does not exist" in capsys.readouterr().err
    manifest = str(world / "manifest.csv")
    assert main(["data", "verify", "--dataset", "touch_and_go", "--root", manifest]) == 2
    assert "is a file; expected the touch_and_go directory" in capsys.readouterr().err


def test_stage1_honours_the_token_grid(tmp_path):
    from convitac.engine.pretrain import pretrain

    over = {**TINY, "data.image_size": 16, "run.out_dir": str(tmp_path), "run.name": "p"}
    with pytest.raises(UserError, match="token_grid 4 exceeds"):
        pretrain(build_config(None, over))
    res = pretrain(build_config(None, {**over, "model.token_grid": 2}))
    from convitac.engine.checkpoint import load_encoder

    assert load_encoder(res["encoder"]).num_tokens == 4


def test_demo_uses_run_out_dir_and_refuses_a_conflict(tmp_path, capsys, monkeypatch):
    seen = {}
    import convitac.experiments.demo as demo

    monkeypatch.setattr(demo, "run_demo", lambda cfg, out_dir, **kw: seen.setdefault("out", out_dir) and 0)  # fmt: skip
    assert main(["demo", "--quick", "--run.out_dir", str(tmp_path / "d")]) == 0
    assert seen["out"] == tmp_path / "d"
    assert main(["demo", "--out", str(tmp_path / "a"), "--run.out_dir", str(tmp_path / "b")]) == 2
    assert "disagree" in capsys.readouterr().err
    assert main(["demo", "--run.name", "x"]) == 2
    assert "names its runs itself" in capsys.readouterr().err


def test_one_persistent_line_per_epoch_without_a_tty_and_with_progress_off(tmp_path, capsys):
    cfg = build_config(None, {**TINY, "run.out_dir": str(tmp_path), "run.name": "e",
                              "model.conditioning": "none", "train.epochs": 3})  # fmt: skip
    train(cfg)
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("train epoch")]
    assert [x.split(" | ")[0] for x in lines] == [f"train epoch {i}/3" for i in (1, 2, 3)]
    assert all("samples/s" in x and "val_accuracy" in x and "eta" in x for x in lines)
