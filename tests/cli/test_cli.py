import json

import pytest

from convitac.cli import build_parser, main
from convitac.data.formats.folder import FolderDataset

TINY = [
    "--synthetic.num_samples",
    "96",
    "--synthetic.num_objects",
    "24",
    "--data.image_size",
    "32",
    "--data.vision_frames",
    "2",
    "--data.touch_frames",
    "2",
]
TRAIN = [
    "--model.name",
    "test_convitac",
    "--contrastive.encoder",
    "test_vit",
    "--contrastive.epochs",
    "1",
    "--train.epochs",
    "1",
    "--run.progress",
    "false",
    "--precision",
    "32-true",
    "--accelerator",
    "cpu",
]


def test_help_lists_every_command_and_option_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("demo", "list", "data", "pretrain", "train", "eval", "export"):
        assert cmd in out
    parser = build_parser()
    help_text = parser._subparsers._group_actions[0].choices["train"].format_help()
    assert "--model.fusion" in help_text and "(default: concat)" in help_text


@pytest.mark.parametrize("what", ["models", "datasets", "encoders", "presets"])
def test_list(capsys, what):
    assert main(["list", what]) == 0
    assert capsys.readouterr().out.strip()


def test_data_synth_then_show(tmp_path, capsys):
    assert main(["data", "synth", "--out", str(tmp_path / "w"), *TINY]) == 0
    assert "Synthetic visual-tactile world" in capsys.readouterr().out
    ds = FolderDataset(tmp_path / "w")
    assert len(ds) == 96
    assert (
        main(["data", "show", str(tmp_path / "w"), "--out", str(tmp_path / "a.png"), "--num", "4"])
        == 0
    )
    assert main(["data", "show", "synthetic", "--out", str(tmp_path / "b.png"), *TINY]) == 0
    from PIL import Image

    for name in ("a.png", "b.png"):
        with Image.open(tmp_path / name) as im:
            assert im.width > 100 and im.height > 100


def test_unknown_override_is_an_error_naming_valid_keys(capsys):
    assert main(["data", "synth", "--out", "x", "--data.imagesize", "32"]) == 2
    err = capsys.readouterr().err
    assert "data.imagesize" in err and "image_size" in err


def test_pretrain_train_eval_export_in_process(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path)]
    assert main(["pretrain", *TINY, *TRAIN, *out, "--run.name", "p"]) == 0
    enc = tmp_path / "p" / "contrastive_encoder.safetensors"
    assert enc.is_file()
    assert (
        main(
            [
                "train",
                *TINY,
                *TRAIN,
                *out,
                "--run.name",
                "t",
                "--contrastive-encoder",
                str(tmp_path / "p"),
            ]
        )
        == 0
    )
    run = tmp_path / "t"
    assert main(["eval", str(run / "best.ckpt"), "--out", str(tmp_path / "m.json")]) == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert 0 <= m["accuracy"] <= 1
    # `convitac eval best.ckpt` reproduces the run's own eval.json exactly (speed aside)
    report = json.loads((run / "eval.json").read_text())
    for key in ("accuracy", "macro_f1", "confusion", "chance", "n"):
        assert m[key] == report[key], key
    import torch

    assert report["best_epoch"] == torch.load(run / "best.ckpt", weights_only=True)["epoch"]
    assert main(["eval", str(run / "export")]) == 0
    assert "accuracy" in capsys.readouterr().out
    # explain the CEC run against a run without CEC, scored against the true contact
    assert (
        main(["train", *TINY, *TRAIN, *out, "--run.name", "n", "--model.conditioning", "none"]) == 0
    )
    ex = tmp_path / "ex"
    assert (
        main(["explain", str(run), "--compare", str(tmp_path / "n"), "--n", "2", "--out", str(ex)])
        == 0
    )
    assert all((ex / f).is_file() for f in ("grid.png", "pca.png", "scores.csv"))
    assert "energy in contact" in capsys.readouterr().out
    assert main(["export", str(run / "best.ckpt"), "--out", str(tmp_path / "exp")]) == 0
    assert (tmp_path / "exp" / "model.safetensors").is_file()


def test_demo_quick(tmp_path, capsys):
    assert main(["demo", "--quick", "--out", str(tmp_path), "--run.progress", "false"]) == 0
    out = capsys.readouterr().out
    assert "| material |" in out and "| grasp |" in out
    assert (tmp_path / "results.csv").is_file() and (tmp_path / "contact_sheet.png").is_file()


def test_short_device_flags_set_the_run_config():
    from convitac.cli import config_from_args

    parser = build_parser()
    args, extra = parser.parse_known_args(
        ["train", "--precision", "bf16-mixed", "--devices", "2", "--accelerator", "cpu"]
    )
    cfg = config_from_args(args, extra)
    assert (cfg.run.precision, cfg.run.devices, cfg.run.accelerator) == ("bf16-mixed", "2", "cpu")
