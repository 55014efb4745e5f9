"""Hardening 3: bad values refused at parse time with their name, the value and what is allowed
(one-line `error:`, exit 2, nothing written), a diverging run stopped at any step count."""

import pytest

from convitac.cli import main

T = ["--synthetic.num_samples", "64", "--synthetic.num_objects", "24", "--data.image_size", "32",
     "--data.vision_frames", "2", "--data.touch_frames", "2", "--model.name", "test_convitac",
     "--model.conditioning", "none", "--train.epochs", "1", "--run.progress", "false"]  # fmt: skip

CASES = [
    (["--run.devices", "0"], "run.devices must be auto, a count >= 1"),
    (["--run.devices", "-1"], "got '-1'"),
    (["--run.devices", "abc"], "got 'abc'"),
    (["--train.warmup_epochs", "inf"], "train.warmup_epochs must be a finite number, got inf"),
    (["--train.lr", "inf"], "train.lr must be a finite number"),
    (["--train.lr", "nan"], "train.lr must be a finite number, got nan"),
    (["--train.weight_decay", "inf"], "train.weight_decay must be a finite number"),
    (["--train.grad_clip", "inf"], "train.grad_clip must be a finite number"),
    (["--contrastive.lr", "inf"], "contrastive.lr must be a finite number"),
    (["--contrastive.temperature", "inf"], "contrastive.temperature must be a finite number"),
    (["--model.embed_dim", "7"], "--model.embed_dim 7 must be divisible by the attention heads"),
    (["--model.kwargs", "{bogus: 1}"], "takes no argument 'bogus'; its arguments: attn_impl"),
    (["--train.ogm_alpha", "0.5"], "train.ogm_alpha needs train.aux_heads > 0"),
    (["--train.min_epochs", "5"], "train.min_epochs (5) must be <= train.epochs (1)"),
    (["--run.strategy", "ddp_spawn"], "ddp_spawn is refused"),
]


@pytest.mark.parametrize(("extra", "message"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_bad_value_is_one_line_naming_it(tmp_path, capsys, extra, message):
    out = ["--run.out_dir", str(tmp_path), "--run.name", "x"]
    assert main(["train", *T, *out, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    assert message in err
    assert not (tmp_path / "x").exists()  # refused before anything is written


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--cluster", "bogus"], "invalid choice: 'bogus'"),
        (["--slurm.timeout_min", "-1"], "expected an integer >= 1, got -1"),
    ],
)
def test_launch_options_are_checked_by_the_parser(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as e:
        main(["study", "--variants", "no_cec", "--seeds", "0", "--out", str(tmp_path), *extra])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_a_run_whose_weights_overflow_stops_at_any_step_count(tmp_path, capsys):
    # one step per epoch, no clipping: the divergence check of 10 steps would never see it
    out = ["--run.out_dir", str(tmp_path), "--run.name", "x", "--train.epochs", "3"]
    code = main(["train", *T, *out, "--train.lr", "1e30", "--train.grad_clip", "null"])
    assert code == 2
    err = capsys.readouterr().err
    assert "diverged" in err and "lower the learning rate" in err
    assert not (tmp_path / "x" / "export").exists()  # nothing exported from a diverged run
