"""CLI guards: no prefix matching, options a command cannot use, refusing to overwrite a dataset,
epochs 0, a task the model was not trained for, classes absent from a split."""

import numpy as np

from convitac.cli import main
from convitac.config import build_config
from convitac.data.tasks import warn_missing_classes
from tests.engine.test_engine import TINY

SYNTH = [
    "--data.image_size",
    "32",
    "--synthetic.num_samples",
    "30",
    "--synthetic.num_objects",
    "24",
]


def test_prefixes_are_not_accepted_as_options(capsys):
    assert main(["train", "--train.epoch", "3"]) == 2
    assert "unknown config key 'train.epoch'" in capsys.readouterr().err


def test_an_option_the_command_cannot_use_is_an_error(tmp_path, capsys):
    assert main(["data", "synth", "--out", str(tmp_path / "w"), "--train.epochs", "3", *SYNTH]) == 2
    err = capsys.readouterr().err
    assert (
        "--train.epochs does not apply to `convitac data synth` (its options: --data.*, --synthetic.*)"
        in err
    )
    assert not (tmp_path / "w").exists()


def test_data_synth_refuses_to_overwrite_a_dataset(tmp_path, capsys):
    out = tmp_path / "w"
    assert main(["data", "synth", "--out", str(out), *SYNTH]) == 0
    before = (out / "manifest.csv").read_text()
    assert main(["data", "synth", "--out", str(out), *SYNTH, "--synthetic.seed", "3"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (out / "manifest.csv").read_text() == before
    assert (
        main(["data", "synth", "--out", str(out), *SYNTH, "--synthetic.seed", "3", "--overwrite"])
        == 0
    )
    assert (out / "manifest.csv").read_text() != before


def test_zero_epochs_is_an_error_before_anything_is_written(tmp_path, capsys):
    assert main(["train", "--train.epochs", "0", "--run.out_dir", str(tmp_path)]) == 2
    assert "train.epochs must be >= 1" in capsys.readouterr().err
    assert main(["pretrain", "--contrastive.epochs", "0", "--run.out_dir", str(tmp_path)]) == 2
    assert "contrastive.epochs must be >= 1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_eval_refuses_a_task_the_model_was_not_trained_for(tmp_path, capsys):
    from convitac.engine.train import train

    cfg = build_config(
        None,
        {
            **TINY,
            "run.out_dir": str(tmp_path),
            "run.name": "m",
            "model.conditioning": "none",
            "train.epochs": 1,
        },
    )
    res = train(cfg)
    assert main(["eval", str(res["run_dir"] / "best.ckpt"), "--data.task", "hardness"]) == 2
    assert "trained for 'material'" in capsys.readouterr().err
    assert main(["eval", str(res["run_dir"] / "best.ckpt")]) == 0
    out = capsys.readouterr().out
    assert "rows: true class, columns: predicted" in out and "ochre-ridged" in out


def test_classes_absent_from_a_split_are_named_with_counts():
    class DS:
        def __init__(self, y):
            self.y = y

        def __len__(self):
            return len(self.y)

        def __getitem__(self, i):
            return {"labels": {"material": int(self.y[i])}}

    said = []
    absent = warn_missing_classes(
        {"train": DS(np.array([0, 1, 2, 2])), "test": DS(np.array([0, 0, 1]))},
        "material",
        ["a", "b", "c"],
        said.append,
    )
    assert absent == {"test": ["c"]}
    assert said == [
        "warning: test split (3 samples) has no material sample of 1 class(es): c; per-class counts a 2, b 1, c 0"
    ]


def test_study_tuned_tells_a_tune_folder_from_one_space(tmp_path, capsys):
    import json

    tune = tmp_path / "tune"
    (tune / "convitac").mkdir(parents=True)  # a search that has not finished a trial
    args = ["study", "--variants", "no_cec", "--seeds", "0", "--out", str(tmp_path / "s")]
    assert main([*args, "--tuned", str(tune)]) == 2
    assert "neither one space's folder (OUT/SPACE/best.json) nor" in capsys.readouterr().err
    for space, trials in (("convitac", 16), ("vtfsa", 12)):
        (tune / space).mkdir(exist_ok=True)
        (tune / space / "best.json").write_text(json.dumps({
            "space": space, "family": space, "overrides": {}, "finished_trials": trials,
        }))  # fmt: skip
    assert main([*args, "--tuned", str(tune)]) == 2  # the folder: every space read, per variant
    assert "unequal tuning budgets" in capsys.readouterr().err
    (tune / "convitac" / "best.json").write_text("{}")
    assert main([*args, "--tuned", str(tune / "convitac")]) == 2  # one space, read alone
    assert "not written by `convitac tune` (no family/overrides)" in capsys.readouterr().err
