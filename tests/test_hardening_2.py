"""Issue 23: no lost runs on a failed overwrite, no stale artefacts, class names honoured at eval
and predict, recorded settings that ran, and a message (not a traceback) for every user error."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from convitac.cli import main

T = [
    "--config", "demo", "--model.name", "test_convitac", "--contrastive.encoder", "test_vit",
    "--synthetic.num_samples", "128", "--synthetic.num_objects", "24", "--data.image_size", "32",
    "--data.vision_frames", "2", "--data.touch_frames", "2", "--train.epochs", "1",
    "--train.batch_size", "32", "--model.conditioning", "none", "--run.progress", "false",
    "--precision", "32-true",
]  # fmt: skip


def _digest(run: Path) -> dict[str, str]:
    return {
        str(f.relative_to(run)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(run.rglob("*"))
        if f.is_file()
    }


@pytest.fixture(scope="module")
def trained_once(tmp_path_factory):
    out = tmp_path_factory.mktemp("trained")
    assert main(["train", *T, "--run.out_dir", str(out), "--run.name", "ow"]) == 0
    return out / "ow"


@pytest.fixture()
def run(trained_once, tmp_path):
    """A copy of a finished tiny run, ``tmp_path/ow``, for a test to change."""
    shutil.copytree(trained_once, tmp_path / "ow")
    return tmp_path / "ow"


# ---- lost work ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad",
    [
        ["--train.batch_size", "0"],
        ["--train.optimizer", "lion"],
        ["--train.lr", "-1"],
        ["--model.token_grid", "0"],
        ["--train.label_smoothing", "2"],
        ["--model.cec_image_size", "30", "--model.conditioning", "both",
         "--model.conditioning_source", "random_frozen"],
    ],
)  # fmt: skip
def test_a_failed_overwrite_loses_nothing(run, bad, capsys):
    before = _digest(run)
    args = ["train", *T, "--run.out_dir", str(run.parent), "--run.name", "ow"]
    assert main([*args, "--run.overwrite", "true", *bad]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert _digest(run) == before


def test_an_overwrite_that_fails_before_its_first_checkpoint_puts_the_old_run_back(
    run, monkeypatch
):
    from convitac.engine import train as train_mod

    before = _digest(run)

    def broken(*a, **k):
        raise RuntimeError("the machine fell over")

    monkeypatch.setattr(train_mod, "fit", broken)
    with pytest.raises(RuntimeError, match="fell over"):
        main(["train", *T, "--run.out_dir", str(run.parent), "--run.name", "ow",
              "--run.overwrite", "true"])  # fmt: skip
    assert _digest(run) == before
    assert not any(p.name.startswith(".ow") for p in run.parent.iterdir())


def test_an_overwrite_killed_before_its_first_checkpoint_is_undone_at_the_next_start(run, capsys):
    from convitac.engine.loop import aside_path

    before = _digest(run)
    run.replace(aside_path(run))  # what a kill -9 after the move and before a checkpoint leaves
    run.mkdir()
    (run / "config.yaml").write_text("{}\n")
    args = ["train", *T, "--run.out_dir", str(run.parent), "--run.name", "ow"]
    assert main(args) == 2  # the restored run is a previous run: not replaced without asking
    captured = capsys.readouterr()
    assert "restored" in captured.out and "holds a previous run" in captured.err
    assert _digest(run) == before and not aside_path(run).exists()


def test_a_successful_overwrite_replaces_the_run_and_leaves_nothing_aside(run, capsys):
    (run / "export" / "model.onnx").write_bytes(b"an old graph")
    args = ["train", *T, "--run.out_dir", str(run.parent), "--run.name", "ow"]
    assert main([*args, "--run.overwrite", "true", "--run.seed", "1"]) == 0
    assert not (run / "export" / "model.onnx").exists()
    assert not any(p.name.startswith(".ow") for p in run.parent.iterdir())


def test_a_directory_without_a_checkpoint_is_not_a_previous_run(tmp_path, capsys):
    run = tmp_path / "half"
    run.mkdir()
    for name in ("config.yaml", "run.json", "weights.json"):  # a start that failed or was killed
        (run / name).write_text("{}\n")
    args = ["train", *T, "--run.out_dir", str(tmp_path), "--run.name", "half"]
    assert main([*args, "--run.resume", "last"]) == 2
    assert "holds no checkpoint to continue from" in capsys.readouterr().err
    assert main(args) == 0 and (run / "best.ckpt").is_file()


def test_values_are_checked_before_the_run_directory_exists(tmp_path, capsys):
    for bad in (["--train.batch_size", "0"], ["--train.optimizer", "lion"],
                ["--model.conditioning", "both", "--model.conditioning_source", "random_frozen",
                 "--model.cec_image_size", "30"]):  # fmt: skip
        assert main(["train", *T, "--run.out_dir", str(tmp_path), "--run.name", "x", *bad]) == 2
        assert not (tmp_path / "x").exists()
    assert main(["train", *T, "--run.out_dir", str(tmp_path), "--run.name", "x"]) == 0


@pytest.mark.slow
def test_the_readme_two_process_command_trains(tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node", "2", "-m", "convitac", "train", *T,
           "--run.devices", "2", "--run.strategy", "ddp", "--accelerator", "cpu",
           "--run.out_dir", str(tmp_path), "--run.name", "ddp"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "ddp" / "best.ckpt").is_file() and (tmp_path / "ddp" / "eval.json").is_file()
    assert json.loads((tmp_path / "ddp" / "run.json").read_text())["world_size"] == 2


def test_a_resume_with_another_seed_is_refused(run, capsys):
    args = ["train", *T, "--run.out_dir", str(run.parent), "--run.name", "ow"]
    assert main([*args, "--train.epochs", "2", "--run.resume", "last", "--run.seed", "1"]) == 2
    assert "run.seed (saved 0, now 1)" in capsys.readouterr().err


# ---- silently wrong -------------------------------------------------------------------------
def test_an_export_over_another_keeps_nothing_of_it(tmp_path, capsys):
    from convitac.engine.checkpoint import EXPORT_FILES

    for name, seed in (("a", "0"), ("b", "1")):
        assert main(["train", *T, "--run.out_dir", str(tmp_path), "--run.name", name,
                     "--run.seed", seed]) == 0  # fmt: skip
    out = tmp_path / "X"
    assert main(["export", str(tmp_path / "a"), "--out", str(out)]) == 0
    (out / "model.onnx").write_bytes(b"a's graph")  # as `--format onnx` would leave it
    assert main(["export", str(tmp_path / "b"), "--out", str(out)]) == 0
    assert not (out / "model.onnx").exists() and "model.onnx" in EXPORT_FILES
    a = json.loads((tmp_path / "b" / "export" / "config.json").read_text())
    assert json.loads((out / "config.json").read_text()) == a
    assert (out / "model.safetensors").read_bytes() == (
        tmp_path / "b" / "export" / "model.safetensors"
    ).read_bytes()


def test_data_synth_overwrite_leaves_nothing_of_the_old_world(tmp_path, capsys):
    w = tmp_path / "w"
    small = ["--synthetic.num_objects", "24", "--data.image_size", "32"]
    assert main(["data", "synth", "--out", str(w), "--synthetic.num_samples", "64", *small,
                 "--videos"]) == 0  # fmt: skip
    assert (w / "vision.mp4").is_file()
    assert main(["data", "synth", "--out", str(w), "--synthetic.num_samples", "32", *small,
                 "--overwrite"]) == 0  # fmt: skip
    assert not (w / "vision.mp4").exists() and not (w / "frames.csv").exists()
    rows = (w / "manifest.csv").read_text().splitlines()[1:]
    listed = {c for r in rows for part in r.split(",")[3:5] for c in part.split(";")}
    on_disk = {str(p.relative_to(w)) for p in w.rglob("*.png")}
    assert on_disk == listed  # no PNG of the old world beside the new one


@pytest.fixture(scope="module")
def folder_model(tmp_path_factory):
    """A model trained on a folder dataset, and that dataset."""
    tmp = tmp_path_factory.mktemp("folder")
    w = tmp / "w"
    assert main(["data", "synth", "--out", str(w), "--synthetic.num_samples", "128",
                 "--synthetic.num_objects", "24", "--data.image_size", "32",
                 "--data.vision_frames", "2", "--data.touch_frames", "2"]) == 0  # fmt: skip
    folder = [a for a in T if a not in ("--config", "demo")]
    assert main(["train", *folder, "--data.dataset", "folder", "--data.root", str(w),
                 "--run.out_dir", str(tmp), "--run.name", "m"]) == 0  # fmt: skip
    return tmp / "m", w


def _relabelled(w: Path, dst: Path, order: list[int]) -> Path:
    """A copy of ``w`` whose material classes are declared in another order (same data)."""
    import csv

    shutil.copytree(w, dst)
    names = json.loads((w / "classes.json").read_text())
    new_names = [names["material"][i] for i in order]
    (dst / "classes.json").write_text(json.dumps({**names, "material": new_names}))
    rows = list(csv.DictReader((w / "manifest.csv").open()))
    for r in rows:
        r["material"] = str(order.index(int(r["material"])))
    with (dst / "manifest.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return dst


def test_eval_and_predict_check_class_names(folder_model, tmp_path, capsys):
    run, w = folder_model
    order = [7, 6, 5, 4, 3, 2, 1, 0]
    w2 = _relabelled(w, tmp_path / "w2", order)
    base = json.loads((run / "eval.json").read_text())["accuracy"]
    assert main(["eval", str(run / "best.ckpt"), "--data.root", str(w2)]) == 2
    assert "another order (pass --map-classes" in capsys.readouterr().err
    out = tmp_path / "e.json"
    assert main(["eval", str(run), "--data.root", str(w2), "--map-classes", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["accuracy"] == pytest.approx(base)
    assert main(["predict", str(run), "--manifest", str(w2 / "manifest.csv")]) == 2
    assert "another order" in capsys.readouterr().err
    assert main(["predict", str(run), "--manifest", str(w2 / "manifest.csv"), "--map-classes"]) == 0
    capsys.readouterr()
    # nine classes: one the model does not know
    names = json.loads((w2 / "classes.json").read_text())
    names["material"] = [*names["material"], "basalt-rough"]
    (w2 / "classes.json").write_text(json.dumps(names))
    assert main(["eval", str(run), "--data.root", str(w2), "--map-classes"]) == 2
    assert "class(es) the model does not know: ['basalt-rough']" in capsys.readouterr().err


def test_a_predict_label_outside_the_model_classes_names_the_row(folder_model, tmp_path, capsys):
    run, w = folder_model
    lines = (w / "manifest.csv").read_text().splitlines()
    head = lines[0].split(",")
    row = lines[1].split(",")
    row[head.index("material")] = "99"
    bad = w / "bad.csv"
    bad.write_text("\n".join([lines[0], ",".join(row)]) + "\n")
    assert main(["predict", str(run), "--manifest", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "row 2" in err and "label 99 is not one of the model's 8 material classes" in err


def test_what_is_recorded_is_what_ran(folder_model, tmp_path, capsys):
    import yaml

    run, w = folder_model
    i = T.index("--data.vision_frames")
    folder = [a for a in T[:i] + T[i + 2 :] if a not in ("--config", "demo")]
    args = ["train", *folder, "--data.dataset", "folder", "--data.root", str(w),
            "--run.out_dir", str(tmp_path), "--run.name", "f3", "--data.vision_frames", "3"]  # fmt: skip
    assert main(args) == 0
    assert "data.vision_frames 3 does not apply" in capsys.readouterr().out
    assert (
        yaml.safe_load((tmp_path / "f3" / "config.yaml").read_text())["data"]["vision_frames"] == 2
    )
    # Stage 1 with test_vit; Stage 2 told another encoder name: the one that ran is recorded
    small = [a for a in T if a not in ("--model.conditioning", "none")]
    assert main(["pretrain", *small, "--contrastive.epochs", "1", "--run.out_dir", str(tmp_path),
                 "--run.name", "p"]) == 0  # fmt: skip
    assert main(["train", *small, "--contrastive-encoder", str(tmp_path / "p"),
                 "--contrastive.encoder", "vit_micro", "--run.out_dir", str(tmp_path),
                 "--run.name", "c"]) == 0  # fmt: skip
    assert "contrastive.encoder 'test_vit'" in capsys.readouterr().out
    saved = yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())
    assert saved["contrastive"]["encoder"] == "test_vit"


@pytest.mark.parametrize(
    "bad, key",
    [
        (["--synthetic.label_noise", "2"], "synthetic.label_noise"),
        (["--synthetic.noise", "-1"], "synthetic.noise"),
        (["--train.warmup_epochs", "-1"], "train.warmup_epochs"),
        (["--data.frame_stride", "0"], "data.frame_stride"),
        (["--precision", "fp8"], "run.precision"),
        (["--contrastive.batch_size", "1"], "contrastive.batch_size"),
        (["--model.cec_frames", "9", "--model.conditioning", "both",
          "--model.conditioning_source", "learned"], "cec_frames 9"),
        (["--accelerator", "mps"], "mps"),
        (["--train.lr", "1e8", "--train.epochs", "3"], "diverged"),
    ],
)  # fmt: skip
def test_invalid_values_are_one_line_messages(tmp_path, capsys, bad, key):
    assert main(["train", *T, "--run.out_dir", str(tmp_path), "--run.name", "v", *bad]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


# ---- messages, not tracebacks ----------------------------------------------------------------
def test_command_line_values_and_damaged_files_are_messages(run, tmp_path, capsys):
    for argv, text in (
        (["predict", str(run), "--top-k", "0"], "expected an integer >= 1, got 0"),
        (
            ["explain", str(run), "--n", "0", "--out", str(tmp_path / "x")],
            "expected an integer >= 1",
        ),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2 and text in capsys.readouterr().err
    export = tmp_path / "copy"
    shutil.copytree(run / "export", export)
    (export / "config.json").write_text("{ not json")
    assert main(["predict", str(export), "--vision", "a", "b", "--touch", "c", "d"]) == 2
    assert "is not valid JSON" in capsys.readouterr().err
    shutil.copy(run / "export" / "config.json", export / "config.json")
    data = (export / "model.safetensors").read_bytes()
    (export / "model.safetensors").write_bytes(data[: len(data) // 2])
    assert main(["predict", str(export), "--vision", "a", "b", "--touch", "c", "d"]) == 2
    assert "truncated or damaged" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["train", *T, "--run.out_dir", str(blocker / "runs"), "--run.name", "r"]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


def test_predict_labels_without_a_frame_column_is_a_message(run, tmp_path, capsys):
    w = tmp_path / "w"
    assert main(["data", "synth", "--out", str(w), "--synthetic.num_samples", "24",
                 "--synthetic.num_objects", "24", "--data.image_size", "32",
                 "--data.vision_frames", "2", "--data.touch_frames", "2", "--videos"]) == 0  # fmt: skip
    capsys.readouterr()
    args = ["predict", str(run), "--vision-video", str(w / "vision.mp4"),
            "--touch-video", str(w / "touch.mp4")]  # fmt: skip
    assert main([*args, "--labels", str(w / "manifest.csv")]) == 2
    assert "missing column(s) ['frame']" in capsys.readouterr().err
    short = w / "short.csv"
    short.write_text("\n".join((w / "frames.csv").read_text().splitlines()[:5]) + "\n")
    assert main([*args, "--labels", str(short)]) == 2
    assert "labels 4 frame(s) but the video has" in capsys.readouterr().err


def test_videos_of_different_lengths_are_a_warning(run, tmp_path, capsys):
    from convitac.data.formats.folder import write_videos
    from convitac.data.worlds.procedural import SyntheticWorld

    world = SyntheticWorld(num_objects=24, image_size=32, vision_frames=2, touch_frames=2)
    ds = world.generate(8)
    write_videos(ds, tmp_path / "long", np.arange(6))
    write_videos(ds, tmp_path / "short", np.arange(2))
    assert main(["predict", str(run), "--vision-video", str(tmp_path / "long" / "vision.mp4"),
                 "--touch-video", str(tmp_path / "short" / "touch.mp4")]) == 0  # fmt: skip
    assert "has 12 frames and" in capsys.readouterr().out


def test_a_closed_pipe_is_quiet_and_the_out_file_is_written(run, tmp_path):
    out = tmp_path / "e.json"
    cmd = f"{sys.executable} -m convitac eval {run} --out {out} | head -c 10"
    res = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr
    assert json.loads(out.read_text())["task"] == "material"


# ---- smaller ----------------------------------------------------------------------------------
def test_run_directories_resolve_to_their_model(run, capsys):
    from convitac import Predictor

    shutil.rmtree(run / "export")  # Predictor and eval fall back to best.ckpt
    assert Predictor.from_pretrained(run).task == "material"
    assert main(["eval", str(run)]) == 0


def test_debug_is_listed_in_the_help(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--debug" in capsys.readouterr().out


def test_a_bad_custom_variant_is_found_before_any_cell_trains(tmp_path, capsys):
    args = ["study", *T, "--variants", "no_cec", "--variant", "bad:model.fusion=mix",
            "--seeds", "0", "--out", str(tmp_path / "s")]  # fmt: skip
    assert main(args) == 2
    assert "variant 'bad': fusion must be one of" in capsys.readouterr().err
    assert not (tmp_path / "s" / "runs").exists()


def test_bench_on_a_small_model_says_the_paper_is_not_comparable():
    from convitac.deploy.bench import bench, format_bench

    rows = bench("test_convitac", image_size=32, frames=2, batch_size=2, repeats=3,
                 precisions=["fp32"])  # fmt: skip
    text = format_bench(rows)
    assert "not comparable" in text and "paired repeats" in text and "RTX 3080Ti) |" not in text


def test_a_dataset_without_test_rows_says_it_was_not_tested(folder_model, tmp_path, capsys):
    _, w = folder_model
    w2 = tmp_path / "w2"
    shutil.copytree(w, w2)
    text = (w2 / "manifest.csv").read_text().replace("\ntest,", "\nval,")
    (w2 / "manifest.csv").write_text(text)
    folder = [a for a in T if a not in ("--config", "demo")]
    assert main(["train", *folder, "--data.dataset", "folder", "--data.root", str(w2),
                 "--run.out_dir", str(tmp_path), "--run.name", "nt"]) == 0  # fmt: skip
    assert (
        "has no test split: this run is selected on val and never tested" in capsys.readouterr().out
    )
    assert not (tmp_path / "nt" / "eval.json").exists()
