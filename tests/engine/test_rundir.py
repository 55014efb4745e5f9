"""A run directory is never touched by a rerun that was not asked for, or that fails validation."""

import pytest

from convitac.config import build_config
from convitac.engine.train import train
from tests.engine.test_engine import TINY


def _cfg(tmp_path, **over):
    return build_config(
        None,
        {
            **TINY,
            "run.out_dir": str(tmp_path),
            "run.name": "r",
            "model.conditioning": "none",
            "train.epochs": 1,
            **over,
        },
    )


def _snapshot(run):
    return {f.name: f.read_bytes() for f in run.iterdir() if f.is_file()}


def test_a_rerun_of_an_existing_name_refuses_and_leaves_the_run_intact(tmp_path):
    res = train(_cfg(tmp_path))
    before = _snapshot(res["run_dir"])
    with pytest.raises(
        ValueError, match="holds a previous run: pass --run.resume last.*--run.overwrite true"
    ):
        train(_cfg(tmp_path))
    with pytest.raises(ValueError, match="unknown model"):  # fails validation: nothing written
        train(_cfg(tmp_path, **{"model.name": "nope", "run.overwrite": "true"}))
    assert _snapshot(res["run_dir"]) == before
    again = train(_cfg(tmp_path, **{"run.overwrite": "true", "train.lr": 0.002}))
    assert "lr: 0.002" in (again["run_dir"] / "config.yaml").read_text()


def test_resume_with_another_model_names_the_keys_and_touches_nothing(tmp_path):
    res = train(_cfg(tmp_path))
    before = _snapshot(res["run_dir"])
    with pytest.raises(
        ValueError, match=r"differing keys: model.fusion \(saved 'concat', now 'sws'\)"
    ):
        train(_cfg(tmp_path, **{"model.fusion": "sws", "run.resume": "last"}))
    assert _snapshot(res["run_dir"]) == before
    # Placement keys may change on resume.
    train(_cfg(tmp_path, **{"run.resume": "last", "run.progress": "false", "data.num_workers": 0}))


def test_a_run_directory_that_is_a_file_is_an_error(tmp_path):
    (tmp_path / "r").write_text("x")
    with pytest.raises(ValueError, match="exists and is a file"):
        train(_cfg(tmp_path))
