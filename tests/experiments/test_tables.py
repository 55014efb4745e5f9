"""convitac tables: rows x columns x seeds, paired statistics, files, resume, shared cells."""

import csv

import pytest
import yaml

from convitac.cli import main
from convitac.experiments import tables as tables_mod
from convitac.experiments.stats import paired
from convitac.experiments.tables import load_budget, load_table, run_tables

TABLE = {
    "title": "Tiny: ConViTac without CEC against two baselines",
    "reference": "Concat",
    "chance": True,
    "columns": {"synthetic": [{"task": "material", "paper": "TaG"}]},
    "rows": [
        {"name": "Concat", "model": "convitac", "overrides": {"model.conditioning": "none"}},
        {"name": "STAM", "model": "stam"},
        {"name": "SSVTP", "model": "ssvtp"},
    ],
    "paper": {"Concat": {"TaG": 79.3}, "STAM": {"TaG": 52.6}},
    "pairs": [["SSVTP", "STAM"]],
}
FAST = {"synthetic.num_samples": 160, "synthetic.num_objects": 24, "probe.epochs": 4}


def _yaml(tmp_path, spec, name="tiny.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec))
    return path


def test_every_shipped_table_and_budget_loads_and_names_real_models():
    import convitac.models  # noqa: F401  (registers every model and encoder)
    from convitac.registry import ENCODERS, MODELS

    for budget in ("smoke", "demo", "paper"):
        b = load_budget(budget)
        for t in tables_mod.TABLE_IDS:
            spec = load_table(t)
            for row in spec["rows"]:
                assert tables_mod.model_name(row, b) in MODELS
                if row.get("encoder"):
                    assert b["encoders"][row["encoder"]] in ENCODERS
            for col in [c for cols in spec["columns"].values() for c in cols]:
                assert col["task"] in ("material", "hardness", "roughness", "grasp")
    assert {r["name"] for r in load_table(1)["rows"]} >= {
        "VT CMC",
        "SSVTP",
        "MViTac",
        "STAM",
        "VTFSA",
        "ConViTac",
    }
    assert "Calandra et al." in {r["name"] for r in load_table(2)["rows"]}
    with pytest.raises(ValueError, match="--table must be one of"):
        load_table(7)
    with pytest.raises(ValueError, match="--budget must be one of"):
        load_budget("huge")


def test_tables_write_every_file_with_hand_checked_statistics_and_resume(tmp_path, monkeypatch):
    path = _yaml(tmp_path, TABLE)
    out = tmp_path / "out"
    res = run_tables([str(path)], "synthetic", [0, 1], "smoke", out, FAST, progress=False)
    files = res["files"]["tiny"]
    for f in (files["csv"], files["md"], files["png"], out / "README.md"):
        assert f.is_file() and f.stat().st_size > 0
    assert len(list((out / "cells").glob("*.json"))) == 2 * 3 + 2  # cells + SSVTP pretraining
    rows = list(csv.DictReader(files["csv"].open()))
    assert len(rows) == 2 * 3  # seeds x rows x columns
    acc = {(r["row"], int(r["seed"])): float(r["test_accuracy"]) for r in rows}
    d = paired([acc["STAM", 0], acc["STAM", 1]], [acc["Concat", 0], acc["Concat", 1]])
    md = files["md"].read_text()
    assert f"| STAM | {100 * d.mean:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] {d.wtl} " in md
    # the table's own pairs, with the same statistics (one pair: Holm leaves p as it is)
    e = paired([acc["SSVTP", 0], acc["SSVTP", 1]], [acc["STAM", 0], acc["STAM", 1]])
    assert (
        f"| SSVTP - STAM | {100 * e.mean:+.1f} [{100 * e.low:+.1f}, {100 * e.high:+.1f}] "
        f"{e.wtl} p(Holm) " in md
    )
    assert all(r["epochs_run"] for r in rows)  # every cell records how far it trained
    assert all(r["touch_swapped_accuracy"] and r["vision_mean_accuracy"] for r in rows)
    assert "| STAM |" in md and "52.6" in md and "paper (their data: TaG)" in md
    ssl = [r for r in rows if r["row"] == "SSVTP"]
    assert (
        all(r["best_test_over_epochs"] for r in ssl)
        and "Best test accuracy over probe epochs" in md
    )
    assert "convitac tables" in (out / "README.md").read_text()

    # A rerun trains nothing and writes the same table.
    def boom(*a, **k):
        raise AssertionError("a finished cell ran again")

    monkeypatch.setattr("convitac.engine.train.train", boom)
    monkeypatch.setattr("convitac.engine.probe.probe", boom)
    monkeypatch.setattr("convitac.engine.pretrain.pretrain", boom)
    again = run_tables([str(path)], "synthetic", [0, 1], "smoke", out, FAST, progress=False)
    assert again["files"]["tiny"]["md"].read_text() == md


def test_identical_cells_of_two_tables_run_once(tmp_path):
    one = _yaml(tmp_path, dict(TABLE, pairs=[], rows=TABLE["rows"][:2]), "one.yaml")
    two = _yaml(
        tmp_path,
        dict(TABLE, pairs=[], rows=[dict(TABLE["rows"][0], name="Baseline")], reference="Baseline"),
        "two.yaml",
    )
    out = tmp_path / "out"
    run_tables([str(one), str(two)], "synthetic", [0], "smoke", out, FAST, progress=False)
    assert len(list((out / "cells").glob("*.json"))) == 2  # Concat (= Baseline) and STAM
    two_rows = list(csv.DictReader((out / "table_two.csv").open()))
    one_rows = list(csv.DictReader((out / "table_one.csv").open()))
    assert (
        two_rows[0]["test_accuracy"]
        == [r for r in one_rows if r["row"] == "Concat"][0]["test_accuracy"]
    )


def test_a_table_without_a_column_for_the_data_is_skipped_or_an_error(tmp_path):
    path = _yaml(tmp_path, TABLE)
    with pytest.raises(ValueError, match="has a column on touch_and_go"):
        run_tables([str(path)], "touch_and_go", [0], "smoke", tmp_path / "o", {}, progress=False)
    with pytest.raises(ValueError, match="--data must be one of"):
        run_tables([str(path)], "imagenet", [0], "smoke", tmp_path / "o", {}, progress=False)
    bad = _yaml(tmp_path, dict(TABLE, reference="Nobody"), "bad.yaml")
    with pytest.raises(ValueError, match="reference 'Nobody' is not a row"):
        load_table(bad)
    bad = _yaml(tmp_path, dict(TABLE, pairs=[["SSVTP", "Nobody"]]), "bad_pair.yaml")
    with pytest.raises(ValueError, match="'pairs' must be \\[row, row\\]"):
        load_table(bad)


def test_tasks_narrow_the_columns_and_a_later_full_run_reuses_their_cells(tmp_path):
    two_cols = {
        "synthetic": [{"task": "material", "paper": "TaG"}, {"task": "grasp", "paper": "FoS"}]
    }
    path = _yaml(tmp_path, dict(TABLE, pairs=[], rows=TABLE["rows"][:1], columns=two_cols))
    out = tmp_path / "out"
    run_tables([str(path)], "synthetic", [0], "smoke", out, FAST, progress=False, tasks=["grasp"])
    rows = list(csv.DictReader((out / "table_tiny.csv").open()))
    assert [r["column"] for r in rows] == ["grasp"]
    assert len(list((out / "cells").glob("*.json"))) == 1
    grasp_acc = rows[0]["test_accuracy"]
    (grasp_cell,) = (out / "cells").glob("*.json")
    written = grasp_cell.stat().st_mtime_ns

    run_tables([str(path)], "synthetic", [0], "smoke", out, FAST, progress=False)
    rows = list(csv.DictReader((out / "table_tiny.csv").open()))
    assert sorted(r["column"] for r in rows) == ["grasp", "material"]
    assert [r["test_accuracy"] for r in rows if r["column"] == "grasp"] == [grasp_acc]
    assert len(list((out / "cells").glob("*.json"))) == 2  # only the material cell was added
    assert grasp_cell.stat().st_mtime_ns == written  # the grasp cell was reused, not rerun

    with pytest.raises(ValueError, match="--tasks hardness: no column"):
        run_tables(
            [str(path)], "synthetic", [0], "smoke", out, FAST, progress=False, tasks=["hardness"]
        )


def test_tuned_rows_take_their_space_and_the_readme_names_the_unsearched_columns(tmp_path, capsys):
    import json

    two_cols = {
        "synthetic": [{"task": "material", "paper": "TaG"}, {"task": "grasp", "paper": "FoS"}]
    }
    path = _yaml(tmp_path, dict(TABLE, pairs=[], rows=TABLE["rows"][:2], columns=two_cols))
    tuned = tmp_path / "tune" / "convitac_no_cec"
    tuned.mkdir(parents=True)
    (tuned / "best.json").write_text(json.dumps({
        "space": "convitac_no_cec", "family": "convitac", "finished_trials": 4, "trial": 2,
        "space_overrides": {"model.conditioning": "none"}, "task": "material", "value": 0.5,
        "overrides": {"train.lr": 0.0025, "train.weight_decay": 0.01},
    }))  # fmt: skip
    out = tmp_path / "out"
    run_tables([str(path)], "synthetic", [0], "smoke", out, FAST, progress=False,
               tuned=tmp_path / "tune")  # fmt: skip
    err = capsys.readouterr().err  # a row left untuned is said before anything runs
    assert f"note: {tmp_path / 'tune'} has no tuned space of the family of the rows STAM:" in err
    lrs = {}
    for f in (out / "runs").glob("seed0/*/config.yaml"):
        cfg = yaml.safe_load(f.read_text())
        lrs[f.parent.name] = (cfg["train"]["lr"], cfg["train"]["weight_decay"])
    concat = [v for k, v in lrs.items() if k.startswith("concat")]
    stam = [v for k, v in lrs.items() if k.startswith("stam")]
    assert len(concat) == 2 and set(concat) == {(0.0025, 0.01)}  # both columns tuned alike
    assert stam and (0.0025, 0.01) not in stam  # no space of its family: untuned
    readme = (out / "README.md").read_text()
    assert "Rows and the space they took: Concat: `convitac_no_cec`" in readme
    assert "Untuned rows (no tuned space of their family): STAM" in readme
    assert (
        "In the `grasp` column, Concat takes the configuration searched on `material`'s val: no "
        "search on `grasp` that fits it was given." in readme
    )
    assert "In the `material` column" not in readme  # it took its own task's search


def test_a_given_preset_is_the_cells_base_and_brings_its_own_world(tmp_path):
    preset = tmp_path / "small_world.yaml"
    preset.write_text(
        yaml.safe_dump(
            {
                "data": {"dataset": "synthetic"},
                "synthetic": {"num_samples": 120, "num_objects": 24},
                "probe": {"epochs": 4},
            }
        )
    )
    path = _yaml(tmp_path, dict(TABLE, pairs=[], rows=TABLE["rows"][:1]))
    out = tmp_path / "out"
    run_tables([str(path)], "synthetic", [0], "smoke", out, progress=False, preset=str(preset))
    (cfg_file,) = (out / "runs").glob("seed0/*/config.yaml")
    cfg = yaml.safe_load(cfg_file.read_text())
    # the preset's world, not the smoke budget's (240 samples, 40 objects); the budget's schedule
    assert cfg["synthetic"]["num_samples"] == 120 and cfg["synthetic"]["num_objects"] == 24
    assert cfg["train"]["epochs"] == 1 and cfg["data"]["image_size"] == 32
    assert f"applied to the `{preset}` preset" in (out / "README.md").read_text()
    with pytest.raises(ValueError, match="is a touch_and_go config"):
        run_tables(
            [str(path)], "synthetic", [0], "smoke", out, progress=False, preset="touch_and_go"
        )


def test_cli_tables_and_probe(tmp_path, capsys):
    spec = dict(TABLE, pairs=[], rows=TABLE["rows"][:1], reference="Concat")
    path = _yaml(tmp_path, spec)
    args = [
        "tables",
        "--table",
        str(path),
        "--seeds",
        "0",
        "--budget",
        "smoke",
        "--out",
        str(tmp_path / "t"),
    ]
    args += [
        "--synthetic.num_samples",
        "160",
        "--synthetic.num_objects",
        "24",
        "--run.progress",
        "false",
    ]
    assert main(args) == 0
    assert "Tiny: ConViTac without CEC" in capsys.readouterr().out
    assert main(["probe", str(tmp_path / "nothing")]) == 2
    assert "no pretrained export" in capsys.readouterr().err


@pytest.mark.slow
def test_all_five_tables_on_the_smoke_budget(tmp_path):
    out = tmp_path / "smoke"
    res = run_tables(list(tables_mod.TABLE_IDS), "synthetic", [0, 1], "smoke", out, progress=False)
    for t in tables_mod.TABLE_IDS:
        for kind in ("csv", "md", "png"):
            assert res["files"][t][kind].is_file()
        rows = list(csv.DictReader(res["files"][t]["csv"].open()))
        spec = load_table(t)
        assert len(rows) == 2 * len(spec["rows"]) * len(spec["columns"]["synthetic"])


def test_tables_run_on_a_prepared_real_dataset_cache(tmp_path):
    from convitac.data.real import prepare
    from tests.data.fixtures import make_touch_and_go, real_cfg

    root = make_touch_and_go(tmp_path / "tag")
    cfg = real_cfg(
        "touch_and_go",
        root,
        **{"data.image_size": 32, "data.vision_frames": 2, "data.touch_frames": 2},
    )
    cache = prepare("touch_and_go", cfg.data, tmp_path / "cache", progress=False)
    spec = {
        "title": "Tiny on Touch and Go",
        "reference": "Concat",
        "columns": {"touch_and_go": [{"task": "material", "paper": "TaG Category"}]},
        "rows": [TABLE["rows"][0], TABLE["rows"][2]],
        "paper": {"Concat": {"TaG Category": 79.3}},
    }
    over = {
        "data.cache": str(cache),
        "data.val_fraction": 0.0,
        "probe.epochs": 3,
        "data.num_workers": 0,
    }
    res = run_tables(
        [str(_yaml(tmp_path, spec))],
        "touch_and_go",
        [0],
        "smoke",
        tmp_path / "o",
        over,
        progress=False,
    )
    rows = list(csv.DictReader(res["files"]["tiny"]["csv"].open()))
    assert {r["row"] for r in rows} == {"Concat", "SSVTP"} and all(
        r["dataset"] == "touch_and_go" for r in rows
    )
    assert "data.protocol=default" in (tmp_path / "o" / "README.md").read_text()


@pytest.mark.slow  # make test-all: keeps make test within about 3 minutes
def test_parallel_jobs_give_the_sequential_tables(tmp_path):
    from convitac.experiments.launch import Launch

    path = _yaml(tmp_path, dict(TABLE, pairs=[], rows=TABLE["rows"][:2]))
    outs = {}
    for name, launch in (("seq", Launch(threads=1)), ("two", Launch(jobs=2, threads=1))):
        res = run_tables([str(path)], "synthetic", [0, 1], "smoke", tmp_path / name, FAST,
                         progress=False, launch=launch)  # fmt: skip
        outs[name] = res["files"]["tiny"]["csv"].read_text()
    strip = lambda text: [r for r in csv.DictReader(text.splitlines())]  # noqa: E731
    a, b = strip(outs["seq"]), strip(outs["two"])
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in a] == [
        {k: v for k, v in r.items() if k != "wall_s"} for r in b
    ]


@pytest.mark.slow
def test_all_tables_smoke_with_two_jobs_and_with_submitit_equal_the_sequential_run(tmp_path):
    """The scale-out issue's check: `--jobs 2` and `--launcher submitit` (its local executor)
    produce the sequential run's tables."""
    texts = {}
    for name, extra in (
        ("seq", []),
        ("jobs", ["--jobs", "2"]),
        ("submitit", ["--launcher", "submitit", "--cluster", "local"]),
    ):
        out = tmp_path / name
        args = ["tables", "--table", "all", "--data", "synthetic", "--budget", "smoke",
                "--seeds", "0", "1", "--threads", "1", "--out", str(out), *extra]  # fmt: skip
        assert main(args) == 0
        texts[name] = {
            t: [
                {k: v for k, v in r.items() if k != "wall_s"}
                for r in csv.DictReader((out / f"table_{t}.csv").open())
            ]  # fmt: skip
            for t in tables_mod.TABLE_IDS
        }
    assert texts["jobs"] == texts["seq"] and texts["submitit"] == texts["seq"]


def test_a_presets_model_kwargs_reach_convitac_rows_only():
    import torch

    from convitac.config import build_config
    from convitac.engine.train import model_kwargs
    from convitac.models import create_model

    base = build_config("sim", {})
    assert base.model.kwargs == {"patch_size": 8}  # the sim preset's ViT patch
    budget = load_budget("demo")
    sample = {"vision": torch.zeros(3, 3, 64, 64), "touch": torch.zeros(3, 3, 64, 64)}
    built = set()
    for row in load_table(2)["rows"]:
        c = tables_mod.cell_config(base, row, {"task": "grasp"}, budget, 0)
        want = {"patch_size": 8} if row["model"] == "convitac" else {}
        assert c.model.kwargs == want, row["name"]
        if c.model.name not in built:  # every row's model builds from its cell's config
            create_model(c.model.name, **model_kwargs(c, 2, sample))
            built.add(c.model.name)
    assert len(built) == 7  # the six baselines and ConViTac
    assert base.model.kwargs == {"patch_size": 8}  # the base is not changed


def test_cells_on_an_untrained_stage1_are_counted_with_their_encoders_val_loss():
    from convitac.experiments.tables import format_table, summarize_table

    spec = {**TABLE, "rows": [*TABLE["rows"], {"name": "ConViTac", "model": "convitac"}]}
    rows = []
    for seed in (0, 1):
        for name in ("Concat", "STAM", "SSVTP", "ConViTac"):
            stage1 = {}
            if name == "ConViTac":  # seed 0's encoder did not train, seed 1's did
                loss, p = (6.41, 0.3) if seed == 0 else (4.2, 0.001)
                stage1 = {
                    "stage1_val_nt_xent": loss,
                    "stage1_val_nt_xent_chance": 6.46,
                    "stage1_val_perm_p": p,
                    "stage1_val_captured": 0.05 if seed == 0 else 0.6,
                    "stage1_not_trained": str(p > 0.01),
                }
            rows.append({
                "row": name, "column": "material", "seed": seed, "test_accuracy": 0.5,
                "val_accuracy": 0.5, "test_chance": 0.125, "best_epoch": 5, "epochs_run": 10,
                **stage1,
            })  # fmt: skip
    summary = summarize_table(spec, rows, "synthetic")
    assert summary["stage1_untrained"] == {
        "n": 1, "of": 8, "losses": [6.41], "chance": 6.46, "p": [0.3]
    }  # fmt: skip
    md = format_table(spec, summary, "synthetic", "smoke", [0, 1])
    assert (
        "**1 of 8 cells condition on a Stage-1 encoder that did not train** (val pairs not told "
        "apart from shuffled pairings, permutation p 0.300 > 0.01; val NT-Xent 6.41" in md
    )
    assert "Stage 1 on val (2 encoders): 1 of 2 align held-out pairs" in md
    assert "mean 32%, range 5% to 60%" in md
    for r in rows:
        r.pop("stage1_not_trained", None)
        r.pop("stage1_val_perm_p", None)
    assert "Stage-1 encoder" not in format_table(
        spec, summarize_table(spec, rows, "synthetic"), "synthetic", "smoke", [0, 1]
    )
