"""Hardening 4, the commands around a trained model and a dataset: ``data show`` of a LeRobot
dataset, ``export`` onto the export it reads, plain progress lines where no terminal is, the
predict table's whole input names, and the imports each ``predict`` form needs (ONNX Runtime
without torch, torch without timm)."""

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from convitac.cli import main
from convitac.config import build_config
from convitac.engine.train import train
from tests.engine.test_engine import TINY

ROOT = Path(__file__).resolve().parents[1]
LEROBOT = ROOT / "tests" / "data" / "fixtures" / "lerobot" / "v30_h264"
KEYS = ["--data.vision_key", "observation.images.cam", "--data.touch_key", "observation.images.gel",
        "--data.image_size", "32", "--data.vision_frames", "2", "--data.touch_frames", "2"]  # fmt: skip


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """A 1-epoch test_convitac (32 px, 2+2 frames) exported with model.onnx beside its weights."""
    tmp = tmp_path_factory.mktemp("h4cli")
    cfg = build_config(None, {**TINY, "run.out_dir": str(tmp), "run.name": "m",
                              "model.conditioning": "none", "train.epochs": 1})  # fmt: skip
    run = train(cfg)["run_dir"]
    assert main(["export", str(run), "--format", "onnx"]) == 0
    return run


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The model's world in the folder format, with a video pair of its test split."""
    out = tmp_path_factory.mktemp("h4world") / "w"
    args = ["data", "synth", "--out", str(out), "--videos", "--synthetic.num_samples", "60",
            "--synthetic.num_objects", "24", "--data.image_size", "32",
            "--data.vision_frames", "2", "--data.touch_frames", "2"]  # fmt: skip
    assert main(args) == 0
    return out


# ---- data show: a LeRobot dataset, named as every other command names it --------------------
@pytest.mark.parametrize(
    "source",
    [
        [str(LEROBOT)],  # the dataset's directory
        ["lerobot", "--data.root", str(LEROBOT)],  # the dataset's name, as train takes it
        ["--data.dataset", "lerobot", "--data.root", str(LEROBOT)],  # no SOURCE: the config's
    ],
)
def test_data_show_draws_a_lerobot_dataset(tmp_path, capsys, source):
    out = tmp_path / "sheet.png"
    assert main(["data", "show", *source, *KEYS, "--num", "3", "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    with Image.open(out) as im:  # three rows of 2 camera + 2 tactile frames at 32 px, x2
        assert im.width > 4 * 32 * 2 and im.height >= 16 + 3 * (64 + 4)


def test_data_show_of_an_unknown_word_names_the_datasets(tmp_path, capsys):
    assert main(["data", "show", "lerobto", "--out", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err
    assert "data show lerobto: no such directory, and not a dataset name" in err
    assert "lerobot" in err and "folder" in err and not (tmp_path / "a.png").exists()


# ---- export onto the export it reads -------------------------------------------------------
def test_export_onto_its_own_export_is_refused_and_writes_nothing(model, capsys):
    export = model / "export"
    before = {p.name: p.stat().st_mtime_ns for p in export.iterdir()}
    for args in (["--out", str(export)], []):  # named, and the default for a run with export/
        assert main(["export", str(model), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1  # one line
        assert f"{export} is the export being read, so there is nothing to write" in err
        assert "exported" not in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in export.iterdir()} == before


# ---- progress: a bar on a terminal, plain lines in a log ------------------------------------
def test_data_prepare_prints_plain_progress_lines_without_a_terminal(tmp_path, capsys):
    args = ["data", "prepare", "--dataset", "lerobot", "--root", str(LEROBOT), *KEYS,
            "--out", str(tmp_path / "cache")]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "\r" not in err  # no bar redrawn into the log
    assert "prepare lerobot: 1/1 unit (100%)" in err.splitlines()[-1]


def test_plain_progress_is_a_line_per_tenth_and_a_bar_on_a_terminal(monkeypatch):
    from convitac.progress import Lines, progress

    buf = io.StringIO()
    bar = Lines(total=1000, desc="tables", unit="job", file=buf)
    for done in range(1, 1001):  # as the tables' tick sets it
        bar.n = done
        bar.refresh()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10 and lines[0].startswith("tables: 100/1000 job (10%)")
    assert "about" in lines[0] and lines[-1].startswith("tables: 1000/1000 job (100%)")
    assert list(Lines(range(3), file=io.StringIO())) == [0, 1, 2]  # iterates like tqdm
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    assert isinstance(progress(total=3), Lines)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert type(progress(total=3)).__name__ == "tqdm"
    assert progress(range(2), disable=True).disable


# ---- the predict table keeps each input's whole name ---------------------------------------
def test_the_predict_table_shows_the_whole_input(model, tmp_path, capsys):
    deep = tmp_path / "a_long_folder_name_of_one_recording_session" / "frames"
    deep.mkdir(parents=True)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(deep / f"{i}.png")
        frames.append(str(deep / f"{i}.png"))
    assert main(["predict", str(model), "--vision", *frames[:2], "--touch", *frames[2:]]) == 0
    out = capsys.readouterr().out.splitlines()
    whole = f"vision={frames[0]};{frames[1]}, touch={frames[2]};{frames[3]}"
    assert out[0].startswith("input ") and out[1].startswith(whole + " ")
    assert out[0].index("class") == out[1].index(whole) + len(whole) + 1  # the columns line up


# ---- imports: ONNX Runtime without torch on every form, torch without timm ----------------
PROBE = """
import sys
from convitac.cli import main
code = main(sys.argv[1:])
assert code == 0, code
heavy = ("torch", "timm", "torchvision")
print("LOADED", sorted({m.split(".")[0] for m in sys.modules if m.split(".")[0] in heavy}))
"""


def _loaded(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    res = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True,
                         env=env, cwd=cwd, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    line = [x for x in res.stdout.splitlines() if x.startswith("LOADED")][-1]
    return set(json.loads(line.removeprefix("LOADED ").replace("'", '"')))


def test_every_onnxruntime_form_runs_without_torch(model, world, tmp_path):
    with (world / "manifest.csv").open() as fh:
        first = next(csv.DictReader(fh))
    vision = [str(world / p) for p in first["vision"].split(";")]
    touch = [str(world / p) for p in first["touch"].split(";")]
    cam, gel = str(world / "vision.mp4"), str(world / "touch.mp4")
    forms = {
        "files": ["--vision", *vision, "--touch", *touch],
        "manifest": ["--manifest", str(world / "manifest.csv")],  # labelled: accuracy printed
        "videos": [
            "--vision-video",
            cam,
            "--touch-video",
            gel,
            "--labels",
            str(world / "frames.csv"),
        ],  # fmt: skip
        "live": [
            "--live",
            "--vision-source",
            cam,
            "--touch-source",
            gel,
            "--no-pace",
            "--out",
            str(tmp_path / "live.jsonl"),
        ],  # fmt: skip
    }
    for name, extra in forms.items():
        loaded = _loaded("predict", str(model), "--runtime", "onnxruntime", *extra, cwd=tmp_path)
        assert loaded == set(), (name, loaded)
    assert len((tmp_path / "live.jsonl").read_text().splitlines()) > 0


def test_predict_under_torch_imports_no_timm(model, world, tmp_path):
    with (world / "manifest.csv").open() as fh:
        first = next(csv.DictReader(fh))
    frames = [str(world / p) for p in first["vision"].split(";") + first["touch"].split(";")]
    args = ["predict", str(model), "--runtime", "torch", "--vision", *frames[:2], "--touch"]
    assert _loaded(*args, *frames[2:], cwd=tmp_path) == {"torch"}
