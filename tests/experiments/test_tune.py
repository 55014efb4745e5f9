"""convitac tune: trials on val only, resumable after kill -9, shared by workers, best.yaml true."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

optuna = pytest.importorskip("optuna")

from convitac.config import build_config  # noqa: E402
from convitac.experiments.tune import load_space, run_tune  # noqa: E402
from convitac.experiments.tuned import match_space, read_best, tuned_spaces  # noqa: E402

SPACE = {
    "family": "convitac",
    "overrides": {"model.conditioning": "none"},
    "params": {
        "train.lr": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True},
        "train.augment": {"type": "categorical", "choices": [False, True]},
        "train.augment_strength": {
            "type": "float", "low": 0.05, "high": 0.4, "when": {"train.augment": True},
        },
        "train.epochs": {"type": "int", "low": 2, "high": 3},
    },
}  # fmt: skip
SMALL = {"synthetic.num_samples": 192, "synthetic.num_objects": 24, "run.progress": False}


def _space(tmp_path, spec=SPACE, name="tiny"):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _study(out, name="tiny"):
    storage = optuna.storages.RDBStorage(f"sqlite:///{out / 'tune.db'}")
    (summary,) = [
        s for s in optuna.get_all_study_summaries(storage) if s.study_name.startswith(name)
    ]
    return optuna.load_study(study_name=summary.study_name, storage=storage)


def test_best_yaml_reproduces_its_trial_and_test_is_never_read(tmp_path, monkeypatch):
    from convitac.engine import modality

    space = _space(tmp_path)
    out = tmp_path / "out"
    scored = []
    real = modality.score_splits

    def spy(model, splits, *a, **k):
        scored.append(sorted(splits))
        return real(model, splits, *a, **k)

    monkeypatch.setattr("convitac.engine.train.score_splits", spy)
    res = run_tune([str(space)], "synthetic", [0], "smoke", out, 3, SMALL)
    info = res["tiny"]
    assert info["finished_trials"] == 3 and info["trials"] == 3
    assert info["pruner"] == "median" and info["prune_after"] == 10  # the budget, as searched
    assert info["task"] == build_config(None, SMALL).data.task  # the task whose val it searched
    study = _study(out)
    # one scoring per trial, of train and val only: the test split never reaches the model
    assert scored == [["train", "val"]] * 3
    # the untuned configuration is the first trial, so the search is never worse than none
    first = study.trials[0]
    assert first.user_attrs.get("untuned") and first.params["train.augment"] is False
    assert first.params["train.lr"] == pytest.approx(1e-3)  # the preset's, in the space's range
    assert info["value"] >= first.value
    for t in study.trials:  # the pruner saw every epoch's val accuracy
        assert t.state.name == "COMPLETE" and len(t.intermediate_values) == t.params["train.epochs"]
        if not t.params["train.augment"]:
            assert "train.augment_strength" not in t.params  # a conditional parameter
    for f in ("best.yaml", "best.json", "trials.csv", "history.png", "importances.png"):
        assert (out / "tiny" / f).stat().st_size > 0, f
    # every epoch's val accuracy of every trial, as the storage holds it
    steps = list(csv.DictReader((out / "tiny" / "intermediate.csv").open()))
    assert len(steps) == sum(len(t.intermediate_values) for t in study.trials)
    for row in steps:
        t = study.trials[int(row["number"])]
        assert float(row["value"]) == pytest.approx(t.intermediate_values[int(row["step"])])
    from convitac.engine.train import train

    cfg = build_config(str(out / "tiny" / "best.yaml"), {"run.out_dir": str(tmp_path / "again")})
    again = train(cfg)
    assert again["val"]["accuracy"] == pytest.approx(info["value"], abs=1e-12)
    assert read_best(out / "tiny")["overrides"] == info["overrides"]
    # a rerun finds the study finished and trains nothing
    monkeypatch.setattr("convitac.experiments.tune.run_trial", lambda *a: pytest.fail("reran"))
    assert (
        run_tune([str(space)], "synthetic", [0], "smoke", out, 3, SMALL)["tiny"]["trial"]
        == (info["trial"])
    )


def _states(out):
    """The trials' states, read with sqlite3 alone (an Optuna storage would race the tune process
    creating the schema)."""
    import sqlite3

    if not (out / "tune.db").exists():
        return []
    try:
        with sqlite3.connect(f"file:{out / 'tune.db'}?mode=ro", uri=True, timeout=5) as db:
            return [s for (s,) in db.execute("SELECT state FROM trials ORDER BY number")]
    except sqlite3.Error:  # not created yet
        return []


def _tune_cmd(space, out, trials, *extra):
    return [
        sys.executable, "-m", "convitac", "tune", "--space", str(space), "--budget", "smoke",
        "--trials", str(trials), "--out", str(out), "--synthetic.num_samples", "384",
        "--synthetic.num_objects", "24", "--run.progress", "false", *extra,
    ]  # fmt: skip


SLOW = {
    **SPACE,
    "params": {**SPACE["params"], "train.epochs": {"type": "int", "low": 3, "high": 4}},
}


def test_kill_9_then_rerun_loses_no_trial_and_computes_none_twice(tmp_path):
    space = _space(tmp_path, SLOW)
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_tune_cmd(space, out, 3), env=env, stdout=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
        states = _states(out)
        if states.count("COMPLETE") == 1 and states.count("RUNNING") == 1:
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the tune finished before it could be killed"
    before = {
        t.number: t.datetime_complete for t in _study(out).trials if t.state.name == "COMPLETE"
    }
    killed = [t for t in _study(out).trials if t.state.name == "RUNNING"]
    assert len(before) == 1 and len(killed) == 1
    subprocess.run(_tune_cmd(space, out, 3), env=env, check=True, stdout=subprocess.DEVNULL)
    trials = _study(out).trials
    complete = [t for t in trials if t.state.name == "COMPLETE"]
    assert len(complete) == 3  # none lost
    for number, when in before.items():  # the finished one was not computed again
        assert trials[number].datetime_complete == when
    dead = trials[killed[0].number]
    assert dead.state.name == "FAIL" and dead.user_attrs["error"] == "its process died"
    retry = [t for t in complete if t.user_attrs.get("retry_of") == dead.number]
    # queued again and run once, with the parameters it had drawn (none if killed before)
    assert len(retry) == 1 and all(retry[0].params[k] == v for k, v in dead.params.items())
    assert len(trials) == 4  # 3 complete + the killed one: nothing else ran


@pytest.mark.slow  # make test-all: keeps make test within about 3 minutes
def test_two_workers_share_one_sqlite_study(tmp_path):
    space = _space(tmp_path, SLOW)
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(
        _tune_cmd(space, out, 6, "--jobs", "2", "--threads", "1"),
        env=env, check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    trials = _study(out).trials
    # exactly the budget, no surplus: 6 finished (the median pruner may stop some after 4)
    assert len(trials) == 6 and {t.state.name for t in trials} <= {"COMPLETE", "PRUNED"}
    pids = {t.user_attrs["pid"] for t in trials}
    assert len(pids) == 2  # both workers took trials of the one study
    info = json.loads((out / "tiny" / "best.json").read_text())
    best = max(t.value for t in trials if t.state.name == "COMPLETE")
    assert info["finished_trials"] == 6 and info["value"] == best


def test_spaces_are_checked_before_anything_runs(tmp_path):
    bad = dict(SPACE, params={"train.lr": {"type": "float", "low": 0.0, "high": 1.0, "log": True}})
    with pytest.raises(ValueError, match="low > 0 with log"):
        load_space(_space(tmp_path, bad, "bad"))
    with pytest.raises(ValueError, match="must be a parameter above it"):
        load_space(
            _space(
                tmp_path,
                dict(
                    SPACE, params={"a.b": {"type": "int", "low": 1, "high": 2, "when": {"c.d": 1}}}
                ),
                "when",
            )  # fmt: skip
        )
    with pytest.raises(ValueError, match="unknown search space"):
        load_space("nope")
    for name in ("convitac", "convitac_no_cec", "vtfsa", "stam", "calandra", "mvitac"):
        assert load_space(name)["params"]  # every shipped space loads


def test_tables_take_the_fitting_space_and_refuse_unequal_budgets(tmp_path):
    def best(name, over, trials):
        (tmp_path / name).mkdir()
        (tmp_path / name / "best.json").write_text(json.dumps({
            "space": name, "family": "convitac", "space_overrides": over,
            "overrides": {"train.lr": 0.002}, "finished_trials": trials, "value": 0.5, "trial": 1,
        }))  # fmt: skip

    best("cec", {"model.conditioning": "both"}, 16)
    best("no_cec", {"model.conditioning": "none"}, 16)
    spaces = tuned_spaces(tmp_path)
    none = build_config(None, {"model.conditioning": "none"})
    both = build_config(
        None, {"model.conditioning": "both", "model.conditioning_source": "learned"}
    )
    assert match_space(spaces, "convitac", none)["space"] == "no_cec"
    assert match_space(spaces, "convitac", both)["space"] == "cec"
    assert match_space(spaces, "vtfsa", none) is None
    best("vtfsa", {}, 12)
    (tmp_path / "vtfsa" / "best.json").write_text(
        (tmp_path / "vtfsa" / "best.json").read_text().replace('"convitac"', '"vtfsa"')
    )
    with pytest.raises(ValueError, match="unequal tuning budgets"):
        tuned_spaces(tmp_path)


def test_the_tuned_note_names_the_searched_task_and_the_columns_that_take_it(tmp_path):
    from convitac.experiments.tuned import tuned_note

    (tmp_path / "stam").mkdir()
    (tmp_path / "stam" / "best.json").write_text(json.dumps({
        "space": "stam", "family": "stam", "overrides": {"train.lr": 0.002},
        "finished_trials": 16, "value": 0.5, "trial": 1,
    }))  # fmt: skip  # an older best.json, without "task": best.yaml beside it says
    (tmp_path / "stam" / "best.yaml").write_text("# header\ndata:\n  task: material\n")
    (tmp_path / "vtfsa").mkdir()
    (tmp_path / "vtfsa" / "best.json").write_text(json.dumps({
        "space": "vtfsa", "family": "vtfsa", "overrides": {}, "task": "material",
        "finished_trials": 16, "value": 0.6, "trial": 0,
    }))  # fmt: skip
    spaces = tuned_spaces(tmp_path)
    assert [s["task"] for s in spaces] == ["material", "material"]
    used = {"STAM": "stam", "VTFSA": "vtfsa", "Calandra et al.": None}
    borrowed = {"grasp": {"material": ["STAM", "VTFSA"]}, "roughness": {"material": ["STAM"]}}
    note = tuned_note(tmp_path, spaces, used, borrowed=borrowed)
    assert "- `stam` (stam): 16 finished trials on `material`, best val 0.500 (trial 1)" in note
    assert (
        "In the `grasp` column, STAM; VTFSA take the configuration searched on `material`'s val: "
        "no search on `grasp` that fits them was given." in note
    )
    assert "In the `roughness` column, STAM takes" in note
    assert "Untuned rows (no tuned space of their family): Calandra et al." in note
    assert "In the" not in tuned_note(tmp_path, spaces, used, borrowed={})
    (tmp_path / "stam" / "best.yaml").unlink()  # neither says: no task named, nothing claimed
    assert "task" in read_best(tmp_path / "stam") and read_best(tmp_path / "stam")["task"] is None


def test_a_cell_takes_the_search_of_its_own_task_and_the_note_names_those_that_borrow(tmp_path):
    """Two folders, a material and a grasp search: grasp cells take the grasp search of their
    family, a family searched on material only borrows it, and the note says which did."""
    from convitac.experiments.tuned import Taken, take_space, tuned_note

    def best(folder, name, family, task, lr, trials=16):
        (tmp_path / folder / name).mkdir(parents=True)
        (tmp_path / folder / name / "best.json").write_text(json.dumps({
            "space": name, "family": family, "overrides": {"train.lr": lr}, "task": task,
            "finished_trials": trials, "value": 0.5, "trial": 1,
        }))  # fmt: skip

    best("tune-material", "stam", "stam", "material", 0.001)
    best("tune-material", "vtfsa", "vtfsa", "material", 0.002)
    best("tune-grasp", "stam", "stam", "grasp", 0.003)
    folders = [tmp_path / "tune-material", tmp_path / "tune-grasp"]
    spaces = tuned_spaces(folders)
    assert [s["label"] for s in spaces] == [
        "tune-material/stam",
        "tune-material/vtfsa",
        "tune-grasp/stam",
    ]
    taken = Taken()
    lrs = {}
    for task in ("material", "grasp"):
        for family in ("stam", "vtfsa"):
            cfg = build_config(None, {"data.task": task})
            take_space(cfg, family, spaces, {}, taken, family.upper())
            lrs[(family, task)] = cfg.train.lr
    assert lrs == {
        ("stam", "material"): 0.001, ("stam", "grasp"): 0.003,
        ("vtfsa", "material"): 0.002, ("vtfsa", "grasp"): 0.002,
    }  # fmt: skip
    assert taken.borrowed() == {"grasp": {"material": ["VTFSA"]}}
    assert taken.used() == {
        "STAM": "tune-material/stam; tune-grasp/stam",
        "VTFSA": "tune-material/vtfsa",
    }
    note = tuned_note(folders, spaces, taken.used(), borrowed=taken.borrowed())
    assert (
        "In the `grasp` column, VTFSA takes the configuration searched on `material`'s val: no "
        "search on `grasp` that fits it was given." in note
    )
    assert "STAM: `tune-material/stam`, `tune-grasp/stam`" in note
    assert "- `tune-grasp/stam` (stam): 16 finished trials on `grasp`" in note
    best("tune-grasp", "vtfsa", "vtfsa", "grasp", 0.004, trials=12)  # budgets compared over all
    with pytest.raises(ValueError, match="unequal tuning budgets"):
        tuned_spaces(folders)
    best("a/tune-grasp", "stam", "stam", "grasp", 0.1)
    with pytest.raises(ValueError, match="share a name"):
        tuned_spaces([tmp_path / "tune-grasp", tmp_path / "a" / "tune-grasp"])
    with pytest.raises(ValueError, match="given twice"):
        tuned_spaces([tmp_path / "tune-grasp", f"{tmp_path / 'tune-grasp'}/"])


def test_a_task_without_a_search_takes_the_first_folders_and_one_task_ties_are_refused(tmp_path):
    """Table I's roughness column with a material and a grasp search of one family: the first
    folder given wins (and the README says so); an own-task space beats a more specific one of
    another task; two equally fitting searches on the cell's task are an error."""
    from convitac.experiments.tuned import Taken, take_space

    def best(folder, name, task, lr, over=None):
        (tmp_path / folder / name).mkdir(parents=True)
        (tmp_path / folder / name / "best.json").write_text(json.dumps({
            "space": name, "family": "convitac", "overrides": {"train.lr": lr}, "task": task,
            "space_overrides": over or {}, "finished_trials": 16, "value": 0.5, "trial": 1,
        }))  # fmt: skip

    best("tm", "convitac", "material", 0.001)
    best("tg", "convitac", "grasp", 0.002)
    rough = build_config(None, {"data.task": "roughness"})
    for order, lr in (
        ((tmp_path / "tm", tmp_path / "tg"), 0.001),
        ((tmp_path / "tg", tmp_path / "tm"), 0.002),
    ):
        taken = Taken()
        cfg = build_config(None, {"data.task": "roughness"})
        take_space(cfg, "convitac", tuned_spaces(order), {}, taken, "ConViTac")
        assert cfg.train.lr == lr
        assert list(taken.borrowed()["roughness"]) == ["material" if lr == 0.001 else "grasp"]
    best("tm", "specific", "material", 0.003, {"model.conditioning": rough.model.conditioning})
    grasp = build_config(None, {"data.task": "grasp"})
    assert (
        match_space(tuned_spaces([tmp_path / "tm", tmp_path / "tg"]), "convitac", grasp)["label"]
        == "tg/convitac"
    )  # its own task's search, though the material one is more specific
    best("tg", "again", "grasp", 0.004)
    with pytest.raises(ValueError, match="both searched on grasp"):
        match_space(tuned_spaces([tmp_path / "tm", tmp_path / "tg"]), "convitac", grasp)


def test_tables_and_study_take_several_tuned_folders_on_the_command_line(tmp_path, capsys):
    from convitac.cli import build_parser, main

    parser = build_parser()
    args = parser.parse_args(["tables", "--out", "o", "--tuned", "tm", "tg"])
    assert args.tuned == ["tm", "tg"]
    args = parser.parse_args(["study", "--out", "o", "--tuned", "tm", "--tuned", "tg"])
    assert args.tuned == ["tm", "tg"]  # repeated, every folder kept
    (tmp_path / "tm" / "convitac").mkdir(parents=True)
    (tmp_path / "tm" / "convitac" / "best.json").write_text("{}")
    cmd = ["study", "--out", str(tmp_path / "o"), "--seeds", "0", "--tuned"]
    assert main([*cmd, str(tmp_path / "tm" / "convitac"), str(tmp_path / "tg")]) == 2
    assert "one space's folder or best.json applies alone" in capsys.readouterr().err


def test_startup_trials_default_to_half_the_budget_and_reach_the_sampler(tmp_path, monkeypatch):
    from convitac.errors import UserError
    from convitac.experiments import tune

    assert [tune.startup_trials(n) for n in (2, 8, 16, 40)] == [4, 4, 8, 10]
    assert tune.startup_trials(16, 3) == 3
    with pytest.raises(UserError, match="--startup-trials must be >= 1, got 0"):
        tune.startup_trials(16, 0)
    seen = []
    monkeypatch.setattr(tune, "_workers", lambda setting, launch: seen.append(setting))
    monkeypatch.setattr(tune, "write_outputs", lambda *a: {})
    space = _space(tmp_path)
    for startup in (None, 4):
        run_tune(
            [str(space)], "synthetic", [0], "smoke", tmp_path / "o", 16, SMALL, startup=startup
        )
    default, four = seen
    assert default.startup == 8 and four.startup == 4
    monkeypatch.setattr(tune, "make_storage", lambda url: optuna.storages.InMemoryStorage())
    assert tune.open_study(default).sampler._n_startup_trials == 8  # what TPE is given
    # another start-up count is another search; 4 (every study's before) keeps its old name
    assert default.study_name != four.study_name
    spec, base = load_space(space), build_config(None, {})
    old = tune.study_name(spec, base, {}, [0], 16, "median", 0)
    assert tune.study_name(spec, base, {}, [0], 16, "median", 0, 4) == old


def test_the_untuned_trial_takes_the_registered_sizes_own_defaults(tmp_path, monkeypatch):
    from convitac.experiments import tune
    from convitac.registry import MODELS

    seen = []
    monkeypatch.setattr(tune, "_workers", lambda setting, launch: seen.append(setting))
    monkeypatch.setattr(tune, "write_outputs", lambda *a: {})
    run_tune(["convitac"], "synthetic", [0], "smoke", tmp_path / "o", 2, SMALL)
    (setting,) = seen
    assert setting.trial_config({}, 0).model.name == "test_convitac"
    # test_convitac fixes 8 px patches (32 px frames, a 4x4 grid); create_convitac's default 16
    # gave a 2x2 grid that the preset's token_grid 4 refuses, so every smoke trial failed
    assert tune.untuned_params(setting)["model.kwargs.patch_size"] == 8
    assert MODELS.get("test_convitac").defaults["patch_size"] == 8


def test_a_resumed_worker_draws_new_configurations_and_the_pruner_waits(tmp_path, monkeypatch):
    from convitac.errors import UserError
    from convitac.experiments import tune

    seen = []
    monkeypatch.setattr(tune, "_workers", lambda setting, launch: seen.append(setting))
    monkeypatch.setattr(tune, "write_outputs", lambda *a: {})
    space = _space(tmp_path)
    run_tune([str(space)], "synthetic", [0], "smoke", tmp_path / "o", 16, SMALL)
    run_tune([str(space)], "synthetic", [0], "smoke", tmp_path / "o", 16, SMALL, prune_after=3)
    setting, three = seen
    assert setting.prune_after == tune.PRUNE_AFTER == 10 and three.prune_after == 3
    # 3 was every study's pruning warm-up before it could be set: those names stay as they were
    spec, base = load_space(space), build_config(None, {})
    old = tune.study_name(spec, base, {}, [0], 16, "median", 0, 8)
    assert tune.study_name(spec, base, {}, [0], 16, "median", 0, 8, 3) == old
    assert tune.study_name(spec, base, {}, [0], 16, "median", 0, 8, 10) != old
    with pytest.raises(UserError, match="--prune-after must be >= 0, got -1"):
        run_tune([str(space)], "synthetic", [0], "smoke", tmp_path / "o", 16, SMALL, prune_after=-1)

    storage = optuna.storages.InMemoryStorage()
    monkeypatch.setattr(tune, "make_storage", lambda url: storage)
    study = tune.open_study(setting)
    assert study.pruner._n_warmup_steps == 10  # what the median pruner is given
    dist = optuna.distributions.FloatDistribution(0.0, 1.0)
    first = [study.ask({"x": dist}).params["x"] for _ in range(3)]  # a fresh study: reproducible
    fresh = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=setting.sampler_seed))
    assert first == [fresh.ask({"x": dist}).params["x"] for _ in range(3)]
    # the rerun after a stop opens the same study: its random start-up does not repeat those draws
    again = [tune.open_study(setting).ask({"x": dist}).params["x"] for _ in range(1)]
    assert again[0] not in first
    assert tune.sampler_seed_for(0, 1, 0) == 1 and tune.sampler_seed_for(0, 1, 3) != 1


def test_a_worker_waits_for_the_pretraining_another_worker_is_computing(tmp_path, monkeypatch):
    # Two workers of a probe's space start on a fresh --out: one claims the shared pretraining,
    # the other must wait for it (it had asserted the result was there and crashed the search).
    import socket
    import threading

    from convitac.experiments import launch, tune
    from convitac.experiments.store import ResultStore

    seen = []
    monkeypatch.setattr(tune, "_workers", lambda setting, launch: seen.append(setting))
    monkeypatch.setattr(tune, "write_outputs", lambda *a: {})
    probe_space = {"family": "ssvtp", "params": {"probe.lr": {"type": "float", "low": 1e-3,
                                                                "high": 1e-1, "log": True}}}  # fmt: skip
    out = tmp_path / "o"
    run_tune([str(_space(tmp_path, probe_space))], "synthetic", [0], "smoke", out, 2, SMALL)
    (setting,) = seen
    pre = ResultStore(out / "pretrain")
    calls, probed = [], []
    weights = pre.root / "runs" / "pretrained-by-the-other-worker"  # recorded relative to pre

    def other_worker_holds_it(job, root, threads=None):
        calls.append(job.key)
        claim = pre.claims / f"{job.key}.claim"
        claim.parent.mkdir(parents=True, exist_ok=True)
        owner = {"host": socket.gethostname(), "pid": os.getppid(), "time": time.time()}
        claim.write_text(json.dumps(owner))  # a live process of this host holds it

        def finish():
            time.sleep(0.3)
            pre.put(job.key, {"path": str(weights)})
            claim.unlink()

        threading.Thread(target=finish).start()
        return "claimed"

    monkeypatch.setattr(launch, "run_one", other_worker_holds_it)
    monkeypatch.setattr(launch, "WAIT_POLL_S", 0.05)
    monkeypatch.setattr(launch, "_splits", lambda cfg: {"train": None, "val": None, "test": None})
    monkeypatch.setattr(
        "convitac.engine.probe.probe",
        lambda cfg, needed, splits, out_dir: (
            probed.append((needed, sorted(splits))) or {"val": {"accuracy": 0.25}}
        ),
    )
    assert tune.run_trial(setting, 0, {}, lambda epoch, value: None) == [0.25]
    assert len(calls) == 1  # it waited instead of computing the pretraining a second time
    assert probed == [(str(weights), ["train", "val"])]  # never test


# ---- hardening 4: a space checked against the config and the model before the first trial -------
def _no_trial(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a trial ran before the space was checked")

    monkeypatch.setattr("convitac.experiments.tune.run_trial", boom)


def test_an_unknown_key_in_a_space_is_refused_before_any_trial(tmp_path, monkeypatch):
    _no_trial(monkeypatch)
    for key, message in [
        ("train.bogus", "bogus"),
        ("model.kwargs.bogus", "takes no argument 'bogus'"),
    ]:
        bad = dict(SPACE, params={**SPACE["params"], key: {"type": "categorical", "choices": [1]}})
        with pytest.raises(ValueError, match=message):
            run_tune(
                [str(_space(tmp_path, bad, "bad"))],
                "synthetic",
                [0],
                "smoke",
                tmp_path / "o",
                2,
                SMALL,
            )
    ranged = dict(SPACE, params={"model.kwargs.patch_size": {"type": "int", "low": 8, "high": 16}})
    with pytest.raises(ValueError, match="patch_size 16 is refused"):
        run_tune([str(_space(tmp_path, ranged, "r"))], "synthetic", [0], "smoke", tmp_path / "o", 2,
                 {**SMALL, "data.image_size": 32})  # fmt: skip


def test_a_choice_the_model_refuses_at_this_image_size_is_never_drawn(tmp_path, capsys):
    space = dict(SPACE, params={"model.kwargs.patch_size": {"type": "categorical", "choices": [8, 16]},
                                "train.epochs": {"type": "int", "low": 1, "high": 1}})  # fmt: skip
    out = tmp_path / "o"
    run_tune([str(_space(tmp_path, space, "p"))], "synthetic", [0], "smoke", out, 2,
             {**SMALL, "data.image_size": 32})  # fmt: skip
    assert "model.kwargs.patch_size 16 refused at data.image_size 32" in capsys.readouterr().out
    assert {t.params["model.kwargs.patch_size"] for t in _study(out, "p").get_trials()} == {8}


def test_given_options_a_trial_would_not_use_are_refused(tmp_path, monkeypatch):
    _no_trial(monkeypatch)
    space = str(_space(tmp_path))
    with pytest.raises(ValueError, match="searches train.epochs"):
        run_tune(
            [space], "synthetic", [0], "smoke", tmp_path / "o", 2, {**SMALL, "train.epochs": "5"}
        )
    with pytest.raises(ValueError, match="whose model at this budget is test_convitac"):
        run_tune([space], "synthetic", [0], "smoke", tmp_path / "o", 2,
                 {**SMALL, "model.name": "convitac_micro"})  # fmt: skip


@pytest.mark.parametrize(("url", "message"), [
    ("bogus://x/y", "not an Optuna storage this machine can open"),
    ("postgresql://u@localhost/db", "--storage postgresql://u@localhost/db"),
    ("journal:/proc/none/j.log", "cannot be written"),
])  # fmt: skip
def test_a_storage_that_cannot_be_opened_is_one_line_before_any_trial(
    tmp_path, monkeypatch, url, message
):
    _no_trial(monkeypatch)
    with pytest.raises(ValueError, match=message):
        run_tune(
            [str(_space(tmp_path))],
            "synthetic",
            [0],
            "smoke",
            tmp_path / "o",
            2,
            SMALL,
            storage=url,
        )


def test_a_failed_trials_reason_is_in_trials_csv(tmp_path, monkeypatch):
    import csv

    from convitac.errors import UserError
    from convitac.experiments import tune

    real = tune.run_trial

    def sometimes(setting, number, overrides, report):
        if number == 1:
            raise UserError("train diverged at step 3: lower the learning rate")
        return real(setting, number, overrides, report)

    monkeypatch.setattr("convitac.experiments.tune.run_trial", sometimes)
    out = tmp_path / "o"
    run_tune([str(_space(tmp_path))], "synthetic", [0], "smoke", out, 2, SMALL)
    rows = list(csv.DictReader((out / "tiny" / "trials.csv").open()))
    failed = [r for r in rows if r["state"] == "FAIL"]
    assert failed and failed[0]["error"] == "train diverged at step 3: lower the learning rate"
    assert all(r["error"] == "" for r in rows if r["state"] == "COMPLETE")


@pytest.mark.parametrize(
    "space", ["convitac", "convitac_no_cec", "vtfsa", "stam", "calandra", "mvitac"]
)
def test_trial_0_of_every_shipped_space_is_the_untuned_configuration(tmp_path, monkeypatch, space):
    """Every searched key has the untuned cell's own value in trial 0 (the model family's
    defaults where the config leaves a key null): STAM's drop_rate was drawn (0.125) instead of
    its default 0.0, since only the ConViTac family's defaults were looked up."""
    import inspect

    from convitac.experiments import tune
    from convitac.registry import MODELS

    seen = []
    monkeypatch.setattr(tune, "_workers", lambda setting, launch: seen.append(setting))
    monkeypatch.setattr(tune, "write_outputs", lambda *a: {})
    monkeypatch.setattr(tune, "check_space", lambda setting, say=print: setting.space)
    run_tune([space], "synthetic", [0], "demo", tmp_path / "o", 2, SMALL)
    (setting,) = seen
    first = tune.untuned_params(setting)
    cfg = setting.trial_config({}, 0)
    registered = MODELS.get(cfg.model.name)
    for key, p in setting.space["params"].items():
        if any(first.get(k) != v for k, v in (p.get("when") or {}).items()):
            assert key not in first  # not drawn under the untuned condition
            continue
        assert key in first, f"{space}: trial 0 draws {key} instead of taking its untuned value"
    if "model.drop_rate" in first and cfg.model.drop_rate is None:
        target = getattr(registered, "factory", None)
        if target is not None:
            default = inspect.signature(target).parameters["drop_rate"].default
            assert first["model.drop_rate"] == registered.defaults.get("drop_rate", default)
