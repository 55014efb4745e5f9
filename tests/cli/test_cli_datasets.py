"""Each real loader through the command line: verify, prepare, then one tiny training run."""

import pytest

from convitac.cli import main
from tests.data.fixtures import (
    make_feeling_of_success,
    make_objectfolder_benchmark,
    make_touch_and_go,
)

TRAIN = [
    "--model.name",
    "test_convitac",
    "--model.conditioning",
    "none",
    "--train.epochs",
    "1",
    "--train.batch_size",
    "4",
    "--run.progress",
    "false",
    "--run.precision",
    "32-true",
    "--data.image_size",
    "32",
]


@pytest.mark.parametrize(
    "name,make,extra",
    [
        (
            "touch_and_go",
            make_touch_and_go,
            ["--data.vision_frames", "2", "--data.touch_frames", "2"],
        ),
        ("objectfolder_real", make_objectfolder_benchmark, ["--data.protocol", "benchmark"]),
        (
            "feeling_of_success",
            make_feeling_of_success,
            ["--data.task", "grasp", "--data.test_fraction", "0.34"],
        ),
    ],
)
def test_verify_prepare_and_train_one_step(tmp_path, capsys, name, make, extra):
    root = make(tmp_path / name)
    assert main(["data", "verify", "--dataset", name, "--root", str(root), *extra]) == 0
    assert "no problems" in capsys.readouterr().out
    cache = tmp_path / "cache"
    assert (
        main(
            [
                "data",
                "prepare",
                "--dataset",
                name,
                "--root",
                str(root),
                "--out",
                str(cache),
                "--data.image_size",
                "32",
                *extra,
            ]
        )
        == 0
    )
    args = [
        "train",
        "--data.dataset",
        name,
        "--data.cache",
        str(cache),
        *TRAIN,
        *extra,
        "--run.out_dir",
        str(tmp_path / "runs"),
        "--run.name",
        "t",
    ]
    assert main(args) == 0
    assert (tmp_path / "runs" / "t" / "export" / "model.safetensors").is_file()


def test_verify_exit_status_and_listing(tmp_path, capsys):
    root = make_touch_and_go(tmp_path / "tag")
    (root / "dataset" / "20220101_000000" / "video_frame" / "0000000007.jpg").unlink()
    assert main(["data", "verify", "--dataset", "touch_and_go", "--root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "1 problem(s): missing_frame 1" in out and "0000000007.jpg" in out


def test_training_on_a_broken_tree_fails_with_the_verify_message_unless_skip_missing(
    tmp_path, capsys
):
    root = make_objectfolder_benchmark(tmp_path / "of")
    (root / "vision" / "2" / "1.png").unlink()
    args = [
        "train",
        "--data.dataset",
        "objectfolder_real",
        "--data.root",
        str(root),
        "--data.protocol",
        "benchmark",
        *TRAIN,
        "--run.out_dir",
        str(tmp_path / "runs"),
    ]
    assert main(args) == 2
    assert "missing_frame" in capsys.readouterr().err
    assert main([*args, "--skip-missing"]) == 0
    assert "skipped 1 of 18 samples" in capsys.readouterr().out


def test_unknown_dataset_for_verify(capsys):
    assert main(["data", "verify", "--dataset", "imagenet", "--root", "."]) == 2
    assert "must be one of" in capsys.readouterr().err
