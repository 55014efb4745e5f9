"""User mistakes get one clear sentence: YAML errors, a missing GPU, a full disk, empty or
untrusted checkpoints, a token grid that does not fit, the precision in run.json."""

import errno
import json
import pickle

import pytest
import torch

from convitac.cli import main
from convitac.engine.checkpoint import atomic_save, load_checkpoint


def test_a_yaml_syntax_error_names_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  epochs: [3\n")
    assert main(["train", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: not valid YAML at line" in err and "Traceback" not in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_is_a_message(tmp_path, capsys):
    assert main(["train", "--accelerator", "cuda", "--run.out_dir", str(tmp_path)]) == 2
    assert "no CUDA device is visible" in capsys.readouterr().err


def test_a_full_disk_is_named_and_leaves_no_partial_file(tmp_path, monkeypatch):
    def full(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc] unexpected pos 128 vs 64")

    monkeypatch.setattr(torch, "save", full)
    target = tmp_path / "last.ckpt"
    with pytest.raises(OSError, match=f"no space left on the device writing {target}") as e:
        atomic_save({"x": 1}, target)
    assert e.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []


def test_empty_and_untrusted_checkpoints_say_why(tmp_path):
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="is empty \\(0 bytes\\)"):
        load_checkpoint(empty)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(pickle.dumps({"model": Evil()}))
    with pytest.raises(ValueError) as e:
        load_checkpoint(evil)
    assert "never runs code" in str(e.value) and "weights_only=False" not in str(e.value)


def test_a_token_grid_larger_than_the_patch_grid_names_the_options():
    from convitac.models import create_model

    with pytest.raises(
        ValueError,
        match="--model.token_grid 8 exceeds the 4x4 patch grid of 32 px.*--data.image_size 64",
    ):
        create_model("test_convitac", num_classes=2, token_grid=8, conditioning="none")


def test_run_json_records_the_precision_string(tmp_path):
    from convitac.config import build_config
    from convitac.engine.train import train
    from tests.engine.test_engine import TINY

    cfg = build_config(
        None,
        {
            **TINY,
            "run.out_dir": str(tmp_path),
            "run.name": "p",
            "model.conditioning": "none",
            "train.epochs": 1,
        },
    )
    res = train(cfg)
    assert json.loads((res["run_dir"] / "run.json").read_text())["precision"] == "32-true"
