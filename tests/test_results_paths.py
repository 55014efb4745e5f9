"""Committed results name no machine's folders: every path under ``docs/results/`` is relative
(a command's to the repository root, as a user there types it; a cell's weights to its store's
folder), and the code writes new results that way, so a reader can rerun them as written."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from convitac.experiments.launch import Job, finished
from convitac.experiments.paths import relative_command, relative_text, relative_values
from convitac.experiments.store import ResultStore

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"

# An absolute path: a "/" that starts a word (after a space, quote, backtick, bracket, "=" or ",";
# not the "/" of W/T/L, 0/0/3, a fraction /255 or a URL's "//") then a name; a SQLite URL with four
# slashes; a Windows drive; a home directory.
ABSOLUTE = re.compile(
    r"(?:^|(?<=[\s\"'`(=,\[{<>]))/[A-Za-z_.][\w.+~@%-]*(?:/[\w.+~@%=*-]*)*"
    r"|sqlite:////[^\s\"'`]*"
    r"|(?<![\w])[A-Za-z]:\\[^\s\"'`]*"
    r"|(?:^|(?<=[\s\"'`(=,]))~/[^\s\"'`]*",
    re.MULTILINE,
)
SYSTEM = ("/proc/", "/dev/", "/sys/")  # the operating system's, the same on every machine


def absolute_paths(text: str) -> list[str]:
    return [m.group(0) for m in ABSOLUTE.finditer(text) if not m.group(0).startswith(SYSTEM)]


def text_files(root: Path) -> list[tuple[Path, str]]:
    """Every file under ``root`` that is UTF-8 text (figures and databases left out)."""
    out = []
    for f in sorted(root.rglob("*")):
        if not f.is_file():
            continue
        raw = f.read_bytes()
        if b"\0" in raw:
            continue
        try:
            out.append((f, raw.decode("utf-8")))
        except UnicodeDecodeError:
            continue
    return out


def test_the_scan_finds_the_paths_old_results_held_and_nothing_else():
    found = [
        '"storage": "sqlite:////work/out/tune-sim/tune.db",',
        "--out /tmp/repro --run.progress false",
        '"path": "/work/out/tables-v3/runs/seed1/s1-1eb7409afa3d/contrastive_encoder.safetensors"',
        "`synthetic.cache=/work/out/simcache`",
        "Tuned configurations from `/home/me/tune` (`convitac tune`)",
        "/work/out/study-v3/runs/seed0/cec-7e3e3247 (val n=596)",
        "--data.root C:\\data\\tag",
        "--out ~/runs/x",
    ]
    for line in found:
        assert absolute_paths(line), line
    kept = [
        "| W/T/L | 0/0/3 | 32/37 † | RMS /255 | +/- 0.0015 | q1 / median / q3 |",
        "--out runs/tables-v3 --storage sqlite:///runs/tune-sim/tune.db",
        "python benchmarks/properties_from_material.py runs/tables-v3/runs/seed*/dino-material-*",
        "see https://github.com/owner/repo/blob/main/x.py and docs/results/tune-sim-equal/",
        "no `avx512_bf16` in /proc/cpuinfo",
    ]
    for line in kept:
        assert not absolute_paths(line), (line, absolute_paths(line))


def test_committed_results_name_no_absolute_path():
    assert RESULTS.is_dir()
    found = {
        f.relative_to(RESULTS).as_posix(): paths
        for f, text in text_files(RESULTS)
        if (paths := absolute_paths(text))
    }
    assert not found, (
        f"{len(found)} files under docs/results/ name absolute paths (name them relative to the "
        f"repository root, a cell's weights relative to its folder): {dict(list(found.items())[:5])}"
    )


def test_committed_cells_name_their_weights_relative_to_their_folder():
    """A cell's ``path`` is read joined to its store's folder (``ResultStore.get``): one relative
    to the project instead (``runs/tables-sim/runs/seed0/...``) would point at nothing there."""
    paths = {}
    for f in RESULTS.rglob("cells/*.json"):
        row = json.loads(f.read_text(encoding="utf-8"))
        if "path" in row:
            paths[f.relative_to(RESULTS).as_posix()] = row["path"]
    assert len(paths) > 100  # every pretraining cell of the committed stores
    wrong = {f: p for f, p in paths.items() if not re.fullmatch(r"runs/seed\d+/[^/]+(/[^/]+)?", p)}
    assert not wrong, dict(list(wrong.items())[:5])


def test_a_command_is_recorded_as_a_user_in_the_project_types_it():
    cmd = (
        "convitac tune --config sim --out /p/runs/t --storage sqlite:////p/runs/t/tune.db "
        "--synthetic.cache=/p/runs/simcache 'model.kwargs={}' --tuned /q/tune "
        "--variant 'wide:data.root=/p/data/tag,train.lr=0.01' --seeds 0 1"
    )
    assert relative_command(cmd, project="/p") == (
        "convitac tune --config sim --out runs/t --storage sqlite:///runs/t/tune.db "
        "--synthetic.cache=runs/simcache 'model.kwargs={}' --tuned ../q/tune "
        "--variant wide:data.root=data/tag,train.lr=0.01 --seeds 0 1"
    )
    assert relative_command("convitac study --out runs/s", project="/p") == (
        "convitac study --out runs/s"
    )
    assert relative_command(None) is None
    # a server's storage is no file: as given
    assert "postgresql://u@host/db" in relative_command(
        "convitac tune --storage postgresql://u@host/db", project="/p"
    )
    config = {"synthetic": {"cache": "/p/runs/simcache", "world": "sim"}, "seeds": [0, "/p/x"]}
    assert relative_values(config, project="/p") == {
        "synthetic": {"cache": "runs/simcache", "world": "sim"},
        "seeds": [0, "x"],
    }
    assert relative_text("/p/s/cells/k.json: JSONDecodeError (W/T/L)", project="/p") == (
        "s/cells/k.json: JSONDecodeError (W/T/L)"
    )


def test_a_store_names_its_weights_relative_to_its_folder_and_finds_them_after_a_move(
    tmp_path, monkeypatch
):
    out = tmp_path / "a"
    store = ResultStore(out)
    weights = out / "runs" / "seed0" / "s1-x" / "encoder.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_text("weights")
    store.put("s1-x", {"kind": "stage1", "path": str(weights), "wall_s": 1.0})
    on_disk = json.loads((out / "cells" / "s1-x.json").read_text())
    assert on_disk["path"] == "runs/seed0/s1-x/encoder.safetensors"
    job = Job("s1-x", "stage1", {})
    assert finished(store, job) and store.get("s1-x")["path"] == str(weights)
    # the whole folder moved (another disk, another machine): its weights are still found
    shutil.move(out, tmp_path / "b")
    moved = ResultStore(tmp_path / "b")
    assert finished(moved, job)
    assert Path(moved.get("s1-x")["path"]).read_text() == "weights"
    # its cells alone copied (docs/results/*/cells/): the weights are not there, the job reruns
    shutil.copytree(tmp_path / "b" / "cells", tmp_path / "c" / "cells")
    assert not finished(ResultStore(tmp_path / "c"), job)
    # a store given relative to the working directory writes the same relative path
    monkeypatch.chdir(tmp_path)
    rel = ResultStore("b")
    rel.put("s1-y", {"kind": "stage1", "path": "b/runs/seed0/s1-x/encoder.safetensors"})
    assert json.loads((tmp_path / "b/cells/s1-y.json").read_text())["path"] == (
        "runs/seed0/s1-x/encoder.safetensors"
    )
    assert finished(rel, Job("s1-y", "stage1", {}))


@pytest.mark.parametrize("older", ["absolute", "cwd"])
def test_a_row_written_before_is_read_as_it_named_its_weights(tmp_path, monkeypatch, older):
    """Rows from before named the weights as the command had them: absolute, or relative to the
    working directory the store ran from; on their own machine they are still found."""
    monkeypatch.chdir(tmp_path)
    weights = tmp_path / "runs" / "s" / "runs" / "seed0" / "s1-z" / "encoder.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_text("weights")
    named = str(weights) if older == "absolute" else "runs/s/runs/seed0/s1-z/encoder.safetensors"
    store = ResultStore("runs/s")
    row = {"kind": "stage1", "path": named, "wall_s": 1.0, "cell": "s1-z"}
    (tmp_path / "runs/s/cells/s1-z.json").write_text(json.dumps(row))
    assert finished(store, Job("s1-z", "stage1", {}))
    assert Path(store.get("s1-z")["path"]).resolve() == weights


def test_a_new_study_records_no_absolute_path(tmp_path, monkeypatch):
    """A study run with absolute paths writes study.json, results.md and cells/ with relative
    ones; a rerun finds its Stage 1 by the relative path and computes nothing."""
    from convitac.config import build_config
    from convitac.experiments import launch
    from convitac.experiments.demo import QUICK
    from convitac.experiments.study import run_study

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "runs" / "s"
    scratch = tmp_path / "scratch"  # the base config's run folder: recorded, the cells' is out's
    over = {**QUICK, "synthetic.num_samples": 96, "train.epochs": 1, "contrastive.epochs": 1}
    cfg = build_config(None, {**over, "run.progress": "false", "run.out_dir": str(scratch)})
    command = f"convitac study --variants cec --seeds 0 --out {out} --run.out_dir {scratch}"
    run_study(cfg, ["cec"], [0], out, progress=False, command=command)
    meta = json.loads((out / "study.json").read_text())
    assert meta["command"] == (
        "convitac study --variants cec --seeds 0 --out runs/s --run.out_dir scratch"
    )
    assert meta["config"]["run"]["out_dir"] == "scratch"
    written = [(out / "study.json"), (out / "results.md"), *sorted((out / "cells").glob("*.json"))]
    for f in written:
        assert not absolute_paths(f.read_text()), (f.name, absolute_paths(f.read_text()))
    stage1 = [json.loads(f.read_text()) for f in (out / "cells").glob("s1-*.json")]
    assert len(stage1) == 1 and stage1[0]["path"].startswith("runs/seed0/")
    monkeypatch.setattr(launch, "compute", lambda job, out: pytest.fail(f"recomputed {job.key}"))
    run_study(cfg, ["cec"], [0], out, progress=False, command=command)


def test_a_new_tune_records_its_storage_and_command_relative_to_the_project(tmp_path, monkeypatch):
    pytest.importorskip("optuna")
    import yaml

    from convitac.experiments.tune import run_tune

    monkeypatch.chdir(tmp_path)
    space = tmp_path / "tiny.yaml"
    space.write_text(
        yaml.safe_dump(
            {
                "family": "convitac",
                "overrides": {"model.conditioning": "none"},
                "params": {"train.lr": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True}},
            }
        )
    )
    out = tmp_path / "runs" / "t"
    over = {"synthetic.num_samples": 96, "synthetic.num_objects": 24, "run.progress": False}
    command = f"convitac tune --space {space} --budget smoke --trials 1 --out {out}"
    info = run_tune([str(space)], "synthetic", [0], "smoke", out, 1, over, command=command)["tiny"]
    assert info["storage"] == "sqlite:///runs/t/tune.db"
    assert (
        info["command"] == "convitac tune --space tiny.yaml --budget smoke --trials 1 --out runs/t"
    )
    for name in ("best.json", "best.yaml"):
        text = (out / "tiny" / name).read_text()
        assert not absolute_paths(text), (name, absolute_paths(text))


def test_a_new_tables_readme_names_its_command_and_overrides_relative_to_the_project(
    tmp_path, monkeypatch
):
    from convitac.experiments.tables import _readme

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "runs" / "tables"
    command = f"convitac tables --table 1 --out {out} --synthetic.cache {tmp_path / 'simcache'}"
    over = {"synthetic.cache": str(tmp_path / "simcache"), "train.epochs": 40}
    text = _readme(
        [{"id": 1}], "synthetic", [0], "smoke", {}, "sim", over, 1.0, ResultStore(out), command
    )
    assert "convitac tables --table 1 --out runs/tables --synthetic.cache simcache" in text
    assert "`synthetic.cache=simcache`, `train.epochs=40`" in text
    assert not absolute_paths(text), absolute_paths(text)
