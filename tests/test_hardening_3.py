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
    (["--data.image_size", "999999"], "data.image_size 999999: "),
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


def test_a_latin1_manifest_is_named_with_its_line_and_byte(tmp_path, tiny_data):
    import numpy as np

    from convitac.data.formats.folder import MANIFEST, FolderDataset, write_folder
    from convitac.data.splits import split_by_group
    from convitac.errors import DataError

    ds = tiny_data.subset(np.arange(12))
    write_folder(ds, tmp_path / "f", split_by_group(ds.object_ids, 0.3, 0.0, seed=0))
    manifest = tmp_path / "f" / MANIFEST
    lines = manifest.read_text(encoding="utf-8").splitlines()
    lines[2] = lines[2] + "é"
    manifest.write_bytes("\n".join(lines).encode("latin-1"))
    with pytest.raises(
        DataError, match=r"manifest .*manifest.csv: not UTF-8 text: byte 0xe9 at line 3"
    ):
        FolderDataset(tmp_path / "f")
    # the same file with a UTF-8 byte-order mark reads
    manifest.write_bytes(b"\xef\xbb\xbf" + "\n".join(lines[:2] + lines[3:]).encode("utf-8"))
    assert len(FolderDataset(tmp_path / "f")) == 11


def test_text_and_json_readers_name_the_file(tmp_path):
    from convitac.errors import DataError, MissingFileError, read_json, read_text

    bad = tmp_path / "r.json"
    bad.write_text('{"a": 1,\n "b": }')
    with pytest.raises(DataError, match=r"r.json: not valid JSON at line 2, column 7"):
        read_json(bad)
    with pytest.raises(MissingFileError, match="no such file"):
        read_text(tmp_path / "nope.yaml", "--config ")
    (tmp_path / "l.yaml").write_bytes(b"a: caf\xe9\n")
    with pytest.raises(DataError, match=r"l.yaml: not UTF-8 text: byte 0xe9 at line 1, column 7"):
        read_text(tmp_path / "l.yaml")


@pytest.mark.parametrize("content", [b"", b"x", b"hello, not tensors\n"])
@pytest.mark.parametrize("option", ["--model.touch_weights", "--model.vision_weights"])
def test_a_bad_weights_file_is_one_line_naming_it(tmp_path, capsys, option, content):
    suffix = ".safetensors" if content != b"hello, not tensors\n" else ".pt"
    f = tmp_path / f"w{suffix}"
    f.write_bytes(content)
    out = ["--run.out_dir", str(tmp_path), "--run.name", "x"]
    assert main(["train", *T, *out, option, str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and str(f) in err and "\n" not in err
    assert "expected" in err or "empty" in err


PATH_CASES = [
    ["eval", "RUN", "--out", "F/x.json"],
    ["explain", "RUN", "--out", "F/x"],
    ["export", "RUN", "--out", "F"],
    ["predict", "RUN", "--out", "F/p.csv", "--vision", "a.png", "--touch", "b.png"],
    ["data", "show", "synthetic", "--out", "F/x.png"],
    ["data", "synth", "--out", "F/x"],
    ["bench", "--out", "F/x.csv"],
    ["study", "--variants", "no_cec", "--seeds", "0", "--out", "F/x"],
    ["tables", "--out", "F"],
    ["tune", "--space", "vtfsa", "--out", "F/x"],
    ["train", *T, "--run.out_dir", "F"],
    ["train", *T, "--synthetic.cache", "F/c"],
    ["pretrain", *T, "--run.out_dir", "F/r"],
]


@pytest.mark.parametrize(
    "argv", PATH_CASES, ids=[" ".join(c[:2]) + " " + c[-1] for c in PATH_CASES]
)
def test_an_output_at_or_beneath_a_file_is_refused_before_any_work(tmp_path, capsys, argv):
    f = tmp_path / "afile"
    f.write_text("not a directory")
    run = tmp_path / "no-run"  # never read: the path check comes first
    argv = [str(f) + a[1:] if a.startswith("F") else str(run) if a == "RUN" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and str(f) in err
    assert "is a file" in err
    assert f.read_text() == "not a directory"


def test_threads_follow_run_threads_then_omp_then_the_affinity(monkeypatch):
    import os

    import torch

    from convitac.cli.options import apply_threads, available_cpus
    from convitac.config import build_config

    before = torch.get_num_threads()
    try:
        assert apply_threads(build_config(None, {"run.threads": 1})) == 1
        assert torch.get_num_threads() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        assert apply_threads(build_config(None, {})) is None  # the user's OMP_NUM_THREADS stands
        monkeypatch.delenv("OMP_NUM_THREADS")
        assert apply_threads(build_config(None, {})) == len(os.sched_getaffinity(0))
        assert available_cpus() == len(os.sched_getaffinity(0))
    finally:
        torch.set_num_threads(before)


def test_a_run_killed_between_best_ckpt_and_its_first_last_ckpt_starts_again(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path), "--run.name", "r"]
    assert main(["train", *T, *out]) == 0
    run = tmp_path / "r"
    for name in ("last.ckpt", "eval.json"):
        (run / name).unlink()
    import shutil

    shutil.rmtree(run / "export")  # as if killed right after epoch 1's best.ckpt
    assert main(["train", *T, *out, "--run.resume", "last"]) == 2
    assert "start it again without --run.resume" in capsys.readouterr().err
    assert main(["train", *T, *out]) == 0  # a plain rerun starts it over
    assert (run / "last.ckpt").is_file() and (run / "export").is_dir()


def test_a_resume_keeps_the_runs_record_and_appends_its_own(tmp_path):
    import json

    out = ["--run.out_dir", str(tmp_path), "--run.name", "r"]
    assert main(["train", *T, *out]) == 0
    first = json.loads((tmp_path / "r" / "run.json").read_text())
    assert main(["train", *T, *out, "--run.resume", "last"]) == 0  # finished: trains no further
    again = json.loads((tmp_path / "r" / "run.json").read_text())
    assert {k: again[k] for k in first} == first  # world_size, started, ... unchanged
    assert len(again["resumes"]) == 1 and again["resumes"][0]["command"] == "train"


def test_a_stage1_encoder_pretrained_with_other_preprocessing_is_refused(tmp_path, capsys):
    base = [a for a in T if a not in ("--model.conditioning", "none")]
    out = ["--run.out_dir", str(tmp_path), "--contrastive.encoder", "test_vit",
           "--contrastive.epochs", "1", "--model.token_grid", "2"]  # fmt: skip
    assert main(["pretrain", *base, *out, "--run.name", "s1"]) == 0
    args = ["train", *base, *out, "--run.name", "t", "--contrastive-encoder", str(tmp_path / "s1")]
    assert main([*args, "--data.background", "first"]) == 2
    err = capsys.readouterr().err
    assert "was pretrained with data.background 'none', this run has 'first'" in err
    assert main(args) == 0  # the same preprocessing trains


def _commands():
    """Every command of the parser with the config sections it takes (built from the parser,
    so a command or option added later is in the tables below by construction)."""
    import argparse

    from convitac.cli import build_parser

    out = []

    def walk(parser, prefix):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, (*prefix, name))
        sections = parser.get_default("sections")
        if prefix and sections:
            out.append((prefix, parser, sections))

    walk(build_parser(), ())
    return out


def _required(parser, tmp_path):
    """Placeholder values for a command's required arguments (never read: validation is first)."""
    args = []
    for action in parser._actions:
        if action.option_strings and action.required:
            args += [action.option_strings[0], str(tmp_path / "out")]
        elif not action.option_strings and action.nargs not in ("?", "*") and action.dest != "help":
            if action.choices is None:
                args.append(str(tmp_path / "nothing"))
    return args


def _float_keys(sections):
    import typing

    from convitac.config import Config, iter_fields

    return [
        key for key, tp, _, _ in iter_fields(Config())
        if key.split(".")[0] in sections and float in (tp, *typing.get_args(tp))
    ]  # fmt: skip


def test_every_command_refuses_a_non_finite_value_for_every_float_option(tmp_path, capsys):
    checked = 0
    for cmd, parser, sections in _commands():
        base = [*cmd, *_required(parser, tmp_path)]
        for key in _float_keys(sections):
            assert main([*base, f"--{key}", "inf"]) == 2, (cmd, key)
            err = capsys.readouterr().err.strip()
            want = f"error: invalid configuration: {key} must be a finite number, got inf"
            assert err.startswith(want) and "\n" not in err, (cmd, key, err)
            checked += 1
    assert checked > 100  # every command with config options, every float key of its sections
    assert not list(tmp_path.iterdir())  # nothing was written


def test_every_command_with_an_out_option_refuses_one_beneath_a_file(tmp_path, capsys):
    import argparse

    from convitac.cli import build_parser

    found = []

    def walk(parser, prefix):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, (*prefix, name))
        if prefix and any("--out" in a.option_strings for a in parser._actions):
            found.append((prefix, parser))

    walk(build_parser(), ())
    f = tmp_path / "afile"
    f.write_text("x")
    for cmd, parser in found:
        args = []
        for action in parser._actions:  # placeholders for what is required besides --out
            if action.option_strings and action.required and "--out" not in action.option_strings:
                args += [action.option_strings[0], "x"]
            elif not action.option_strings and action.nargs not in ("?", "*"):
                args += [] if action.choices is not None else [str(tmp_path / "nothing")]
        assert main([*cmd, *args, "--out", str(f / "sub")]) == 2, cmd
        err = capsys.readouterr().err.strip()
        assert err == f"error: --out {f / 'sub'}: {f} is a file, not a directory", (cmd, err)
    assert len(found) >= 12


def test_a_corrupt_stage1_record_is_named(tmp_path, capsys):
    base = [a for a in T if a not in ("--model.conditioning", "none")]
    out = ["--run.out_dir", str(tmp_path), "--contrastive.encoder", "test_vit",
           "--contrastive.epochs", "1", "--model.token_grid", "2"]  # fmt: skip
    assert main(["pretrain", *base, *out, "--run.name", "s1"]) == 0
    record = tmp_path / "s1" / "contrastive_encoder.json"
    record.write_text('{"arch": "vit", ')
    args = ["train", *base, *out, "--run.name", "t", "--contrastive-encoder", str(tmp_path / "s1")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "contrastive encoder record" in err and "not valid JSON at line 1" in err
