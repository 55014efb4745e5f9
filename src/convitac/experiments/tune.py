"""``convitac tune``: equal-budget hyperparameter search on val with Optuna, one study per family.

A *search space* (``convitac/configs/tune/NAME.yaml``, or any YAML of the same form) names a model
family as a row of ``tables`` does (``family``: ``convitac``, ``vtfsa``, ``mvitac``, ...; optional
``encoder`` and ``overrides``) and the parameters to search, each a dotted config key
(``model.kwargs.NAME`` reaches one factory argument) with a distribution::

    family: convitac
    overrides: {model.conditioning: none}
    params:
      train.lr: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
      train.batch_size: {type: categorical, choices: [32, 64, 128]}
      train.augment_strength: {type: float, low: 0.05, high: 0.4, when: {train.augment: true}}

A trial's configuration is exactly a ``tables`` cell's (:func:`~convitac.experiments.tables.
cell_config`: the preset, the budget, the family, the seed) with the sampled values on top. Its
objective is the val accuracy of the checkpoint selected on val (the mean over ``seeds``); the
test split is never read (``train(score_test=False)``). The pruner sees the first seed's val
accuracy after every epoch. Stage 1 (and a self-supervised baseline's pretraining) does not
depend on the searched Stage-2 keys: it is computed once and kept in ``OUT/pretrain``.

Every space of one call gets the same number of *finished* trials (complete or pruned): the
budget of a fair comparison. Storage is an Optuna RDB (default ``sqlite:///OUT/tune.db``) or a
journal file (``--storage journal:PATH``, for a shared filesystem); the study of a space is named
by the space, and by a hash of everything its trials depend on, so a rerun with the same
settings continues it and one with other settings starts another. Several workers (``--jobs``,
``--launcher submitit``, or a second ``convitac tune`` on the same ``--out``) share a study: a
lock in ``OUT`` makes "count the trials, start one" atomic for workers on one filesystem. A trial
whose process died (``kill -9``, a lost node) is marked failed and its parameters are queued
again when a worker on that host starts; nothing finished is computed twice.

Outputs per space, in ``OUT/SPACE/``: ``best.yaml`` (the best trial's whole configuration, a
preset ``train --config`` reads), ``best.json`` (its overrides, value, trial and budget, which
``study --tuned`` and ``tables --tuned`` read, :mod:`~convitac.experiments.tuned`),
``trials.csv``, ``intermediate.csv`` (every trial's val accuracy at each epoch it reported, what
the pruner saw), ``history.png`` and ``importances.png``: with ``trials.csv`` the whole record
of the search, so a folder committed without its storage still holds every number it made.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import fcntl
import hashlib
import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from convitac.config import Config, config_from_dict, validate
from convitac.errors import UserError
from convitac.experiments.launch import Launch
from convitac.experiments.tuned import apply

PARAM_TYPES = ("float", "int", "categorical")
PRUNERS = ("median", "hyperband", "none")
# A trial's keys that say where it is written: the best configuration leaves them out.
PLACEMENT = ("out_dir", "name", "resume", "overwrite", "progress")


def optuna_module() -> Any:
    from convitac.data.decode import optional_module

    return optional_module("optuna", "tune", "convitac tune")


# ---- search spaces ------------------------------------------------------------------------------
def space_names() -> list[str]:
    return sorted(
        p.name[:-5]
        for p in resources.files("convitac.configs").joinpath("tune").iterdir()
        if p.name.endswith(".yaml")
    )


def load_space(name: str | Path) -> dict[str, Any]:
    """A search space: a shipped name (``convitac``) or a YAML path; checked before anything runs."""
    path = Path(str(name))
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise UserError(f"search space {path}: no such file")
        text, source, stem = path.read_text(encoding="utf-8"), str(path), path.stem
    elif str(name) in space_names():
        text = resources.files("convitac.configs").joinpath(f"tune/{name}.yaml").read_text()
        source, stem = f"search space {name}", str(name)
    else:
        raise UserError(
            f"unknown search space {str(name)!r}: a YAML path or one of {', '.join(space_names())}"
        )
    try:
        spec = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        raise UserError(f"{source}: not valid YAML ({e})") from None
    if not isinstance(spec, dict) or "family" not in spec or not spec.get("params"):
        raise UserError(f"{source}: expected a mapping with 'family' and 'params'")
    spec.setdefault("name", stem)
    for key, p in spec["params"].items():
        where = f"{source}: {key}"
        if "." not in key:
            raise UserError(f"{where}: a parameter is a dotted config key (section.key)")
        if not isinstance(p, dict) or p.get("type") not in PARAM_TYPES:
            raise UserError(f"{where}: 'type' must be one of {', '.join(PARAM_TYPES)}")
        if p["type"] == "categorical":
            if not isinstance(p.get("choices"), list) or not p["choices"]:
                raise UserError(f"{where}: a categorical parameter needs a list of 'choices'")
        else:
            low: Any = p.get("low")
            high: Any = p.get("high")
            if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in (low, high)):
                raise UserError(f"{where}: 'low' and 'high' must be finite numbers")
            if low > high or (p.get("log") and low <= 0):
                raise UserError(f"{where}: need low <= high (and low > 0 with log: true)")
        for dep in p.get("when") or {}:
            if dep not in spec["params"] or list(spec["params"]).index(dep) > list(
                spec["params"]
            ).index(key):
                raise UserError(f"{where}: 'when' names {dep}, which must be a parameter above it")
    return spec


def _candidates(p: dict[str, Any]) -> list[Any]:
    """The values of one parameter that stand for all it can draw: every choice, or both ends."""
    if p["type"] == "categorical":
        return list(p["choices"])
    lo, hi = p["low"], p["high"]
    return [int(lo), int(hi)] if p["type"] == "int" else [float(lo), float(hi)]


def check_space(setting: Setting, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Refuse, before any trial, a space whose parameters the config or the model cannot take.

    Each value a parameter can draw (every choice; a range's two ends) is applied to the untuned
    trial configuration, with the ``when`` conditions it needs, and checked as a cell is
    (:func:`~convitac.engine.preflight.preflight`: config keys, ranges, the model's factory
    arguments at this image size). A categorical choice the model refuses here (a 16 px patch on
    32 px frames) is dropped from the space with a note; a space left with no choice, an unknown
    key or a range end refused is an error naming the key and the value. Returns the space the
    search draws from (the same object when nothing was dropped)."""
    from convitac.engine.preflight import preflight

    space = setting.space
    params = space["params"]
    kept: dict[str, Any] = {}
    for key, p in params.items():
        needs = dict(p.get("when") or {})
        refused: list[tuple[Any, str]] = []
        for value in _candidates(p):
            try:
                preflight(setting.trial_config({**needs, key: value}, setting.seeds[0]), "cell")
            except UserError as e:
                refused.append((value, str(e)))
        bad = [v for v, _ in refused]
        if p["type"] != "categorical" and refused:
            value, why = refused[0]
            raise UserError(f"search space {space['name']}: {key} {value!r} is refused: {why}")
        if p["type"] == "categorical" and len(bad) == len(p["choices"]):
            value, why = refused[0]
            raise UserError(
                f"search space {space['name']}: no value of {key} can be trained here "
                f"({value!r}: {why})"
            )
        if refused:
            choices = [c for c in p["choices"] if c not in bad]
            say(
                f"note: search space {space['name']}: {key} "
                + ", ".join(repr(v) for v in bad)
                + f" refused at data.image_size {setting.base['data']['image_size']} "
                f"({refused[0][1]}); the search draws from {choices}"
            )
            kept[key] = {**p, "choices": choices}
    if not kept:
        return space
    return {**space, "params": {k: kept.get(k, p) for k, p in params.items()}}


def given_and_searched(
    setting: Setting, overrides: dict[str, Any] | None, asked_model: str | None
) -> None:
    """Refuse options a trial would not use: a key the space searches (its draw wins), and a
    model other than the one the space's family trains at this budget."""
    searched = sorted(k for k in (overrides or {}) if k in setting.space["params"])
    if searched:
        key = searched[0]
        raise UserError(
            f"--{key} {(overrides or {})[key]}: search space {setting.space['name']} searches {key}, "
            "so every trial draws it and the value given would not be used; drop the option, or "
            "give a space without that parameter"
        )
    trains = setting.trial_config({}, setting.seeds[0]).model.name
    if asked_model is not None and asked_model != trains:
        raise UserError(
            f"--model.name {asked_model}: search space {setting.space['name']} tunes the "
            f"{setting.space['family']!r} family, whose model at this budget is {trains} (as "
            "its tables row); choose the model with --budget, or with a space whose overrides "
            "set model.name"
        )


def suggest(trial: Any, params: dict[str, Any]) -> dict[str, Any]:
    """Sample one value per parameter (in order; a ``when`` parameter only where its condition
    holds): the trial's overrides."""
    out: dict[str, Any] = {}
    for key, p in params.items():
        if any(out.get(k) != v for k, v in (p.get("when") or {}).items()):
            continue
        if p["type"] == "float":
            out[key] = trial.suggest_float(
                key, p["low"], p["high"], log=bool(p.get("log")), step=p.get("step")
            )
        elif p["type"] == "int":
            out[key] = trial.suggest_int(
                key, int(p["low"]), int(p["high"]), step=int(p.get("step", 1)),
                log=bool(p.get("log")),
            )  # fmt: skip
        else:
            out[key] = trial.suggest_categorical(key, p["choices"])
    return out


# Epochs every trial trains before the pruner may stop it. The ViT families' val accuracy stays
# near chance for their first epochs on the sim world (0.13-0.25 at epochs 1-5 in trials that
# ended at 0.68-0.80), so a median taken there ranks trials on noise; 10 is half the smallest
# epoch cap the shipped spaces draw (20). The first searches pruned from epoch 4 (3 here).
PRUNE_AFTER = 10


# ---- one trial ----------------------------------------------------------------------------------
@dataclass
class Setting:
    """What every trial of one space shares (picklable: it travels to worker processes)."""

    space: dict[str, Any]
    base: dict[str, Any]  # Config.to_dict() of the tables base config
    budget: dict[str, Any]
    seeds: list[int]
    out: str
    trials: int
    study_name: str
    storage: str
    pruner: str
    sampler_seed: int
    startup: int  # random trials before TPE models the results (startup_trials)
    prune_after: int = PRUNE_AFTER  # epochs every trial runs before the pruner may stop it

    def row(self) -> dict[str, Any]:
        s = self.space
        return {
            "name": s["name"],
            "model": s["family"],
            "encoder": s.get("encoder"),
            "overrides": s.get("overrides") or {},
        }

    def trial_config(self, overrides: dict[str, Any], seed: int) -> Config:
        from convitac.experiments.tables import cell_config

        base = config_from_dict(copy.deepcopy(self.base))
        task = {"task": base.data.task}
        return validate(apply(cell_config(base, self.row(), task, self.budget, seed), overrides))


def _val_only(splits: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in splits.items() if k != "test"}


def run_trial(
    setting: Setting, number: int, overrides: dict[str, Any], report: Callable[[int, float], None]
) -> list[float]:
    """Train (or probe) the trial's configuration on each seed; the val accuracies, per seed."""
    from convitac.engine.probe import probe
    from convitac.engine.train import train
    from convitac.experiments.launch import (
        Launch,
        _splits,
        jobs_for,
        kind_of,
        run_one,
        wait_for_others,
    )
    from convitac.experiments.store import ResultStore

    out = Path(setting.out)
    vals = []
    for i, seed in enumerate(setting.seeds):
        cfg = setting.trial_config(overrides, seed)
        cfg.run.out_dir = str(out / setting.space["name"] / "trials" / f"trial-{number:04d}")
        cfg.run.name = f"seed{seed}"
        cfg.run.overwrite, cfg.run.resume, cfg.run.progress = True, None, False
        jobs = jobs_for(cfg, cfg.run.name)
        needed = None
        if len(jobs) == 2:  # its Stage 1 / pretraining: once, shared by every trial and space
            pre = ResultStore(out / "pretrain")
            while jobs[0].key not in pre:  # another worker may be computing it: wait for it
                run_one(jobs[0], pre.root)
                wait_for_others(pre, [jobs[0]], pre.root, Launch())
            row = pre.get(jobs[0].key)
            assert row is not None, jobs[0].key
            needed = row["path"]
        splits = _val_only(_splits(cfg))
        if kind_of(cfg) == "probe":
            assert needed is not None
            res = probe(cfg, needed, splits, out_dir=Path(cfg.run.out_dir) / cfg.run.name)
        else:
            res = train(cfg, needed, splits, on_val=report if i == 0 else None, score_test=False)
        vals.append(float(res["val"]["accuracy"]))
    return vals


# ---- storage, the lock, stale trials --------------------------------------------------------------
def make_storage(url: str) -> Any:
    """An Optuna storage from ``URL``: an RDB URL (``sqlite:///...``, ``postgresql://...``) or
    ``journal:PATH`` (a journal file, for a filesystem several hosts share). A URL that names no
    known database, a driver that is not installed or a place that cannot be written is one line
    naming the URL."""
    try:
        return _make_storage(url)
    except UserError:
        raise
    except ModuleNotFoundError as e:
        raise UserError(
            f"--storage {url}: its database driver {e.name!r} is not installed (pip install it, "
            "or use sqlite:///FILE or journal:PATH)"
        ) from None
    except OSError as e:
        raise UserError(f"--storage {url}: cannot be written ({e.strerror or e})") from None
    except Exception as e:  # SQLAlchemy's ArgumentError, NoSuchModuleError, OperationalError
        kind = type(e).__name__
        first = str(e).strip().splitlines()[0] if str(e).strip() else kind
        raise UserError(
            f"--storage {url}: not an Optuna storage this machine can open ({first})"
        ) from None


def _make_storage(url: str) -> Any:
    optuna = optuna_module()
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(url[len("journal:") :])
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    if "://" not in url:
        raise UserError(
            f"--storage {url!r}: expected an Optuna RDB URL (sqlite:///FILE, postgresql://..., "
            "mysql://...) or journal:PATH"
        )
    return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 60}}
                                      if url.startswith("sqlite") else {})  # fmt: skip


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """An exclusive lock on ``OUT/.tune.lock`` (workers on one filesystem)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".tune.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def requeue_dead(study: Any) -> list[int]:
    """Trials left RUNNING by a dead process of this host: marked failed, parameters queued
    again. Call it holding :func:`locked`."""
    optuna = optuna_module()
    host = socket.gethostname()
    requeued = []
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        pid = t.user_attrs.get("pid")
        # a worker asks for a trial and records its host and pid under the lock this caller
        # holds: a running trial without them lost its process inside that step
        if pid is not None and (t.user_attrs.get("host") != host or _alive(int(pid))):
            continue
        study._storage.set_trial_user_attr(t._trial_id, "error", "its process died")
        study._storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
        study.enqueue_trial(t.params, user_attrs={"retry_of": t.number}, skip_if_exists=False)
        requeued.append(t.number)
    return requeued


def finished_trials(study: Any) -> list[Any]:
    optuna = optuna_module()
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return list(study.get_trials(deepcopy=False, states=done))


def open_study(setting: Setting, worker: int = 0) -> Any:
    """Open (or create) the space's study for ``worker``.

    The sampler's seed is ``sampler_seed + worker`` on a new study, so a fresh search is
    reproducible; a worker that joins a study with trials in it (a rerun after a stop, a second
    ``tune`` process) also mixes in how many there are, else its seeded random start-up would
    draw again the configurations the first run already tried (seen 2026-12-24: a resumed search
    repeated three of its first trials)."""
    optuna = optuna_module()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warmup = setting.prune_after
    pruner = {
        "median": lambda: optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=warmup),
        "hyperband": lambda: optuna.pruners.HyperbandPruner(min_resource=max(1, warmup)),
        "none": lambda: optuna.pruners.NopPruner(),
    }[setting.pruner]()
    with locked(Path(setting.out)):  # workers starting together on a new database: one creates it
        study = optuna.create_study(
            storage=make_storage(setting.storage),
            study_name=setting.study_name,
            direction="maximize",
            pruner=pruner,
            load_if_exists=True,
        )
        existing = len(study.get_trials(deepcopy=False))
    study.sampler = optuna.samplers.TPESampler(  # seeded once the study's trials are known
        seed=sampler_seed_for(setting.sampler_seed, worker, existing),
        n_startup_trials=setting.startup,
    )
    return study


def sampler_seed_for(base: int, worker: int, existing: int) -> int:
    """``base + worker`` for a new study; another seed per number of trials already in it."""
    return base + worker + 100_003 * existing


def untuned_params(setting: Setting) -> dict[str, Any]:
    """The values the untuned cell has for the space's parameters, where the space can hold them:
    queued as a study's first trial, so the search is never worse on val than not searching."""
    import inspect

    from convitac.config import iter_fields
    from convitac.models import create_model  # noqa: F401  (registers every family)
    from convitac.registry import MODELS

    cfg = setting.trial_config({}, setting.seeds[0])
    values = {key: value for key, _, value, _ in iter_fields(cfg)}
    registered = MODELS.get(cfg.model.name)
    target = getattr(registered, "factory", None)  # a baseline's class
    if target is None and setting.space["family"] == "convitac":
        from convitac.models.convitac import create_convitac

        target = create_convitac
    factory: dict[str, Any] = {}
    if target is not None:
        factory = {
            n: p.default
            for n, p in inspect.signature(target).parameters.items()
            if p.default is not inspect.Parameter.empty
        }  # then what the registered size fixes (test_convitac: 8 px patches, not 16)
    factory.update(getattr(registered, "defaults", {}))
    out: dict[str, Any] = {}
    for key, p in setting.space["params"].items():
        if key.startswith("model.kwargs."):
            name = key[len("model.kwargs.") :]
            value = cfg.model.kwargs.get(name, factory.get(name))
        else:
            value = values.get(key)
            if value is None and key.startswith("probe."):  # the probe preset's own setting
                from convitac.engine.probe import probe_settings

                value = probe_settings(cfg).get(key.split(".", 1)[1])
            elif value is None:
                value = factory.get(key.split(".", 1)[1])
        if any(out.get(k) != v for k, v in (p.get("when") or {}).items()):
            continue  # not drawn for this configuration
        if p["type"] == "categorical":
            if value in p["choices"]:
                out[key] = value
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            if p["low"] <= value <= p["high"] and (
                p["type"] == "float" or float(value).is_integer()
            ):
                step = p.get("step")
                if (
                    not step
                    or abs((value - p["low"]) / step - round((value - p["low"]) / step)) < 1e-9
                ):
                    out[key] = int(value) if p["type"] == "int" else float(value)
    return out


# ---- a worker -----------------------------------------------------------------------------------
MAX_FAILED_SHARE = 1.0  # a space stops once its failed trials reach this share of its budget


def work(setting: Setting, worker: int = 0, threads: int | None = None) -> int:
    """Run trials of one space until it has ``trials`` finished ones; returns how many this
    worker finished. A worker's entry point (local processes, submitit jobs)."""
    optuna = optuna_module()
    if threads:
        import torch

        torch.set_num_threads(threads)
    out = Path(setting.out)
    study = open_study(setting, worker)
    mine = 0
    while True:
        with locked(out):
            requeue_dead(study)
            trials = study.get_trials(deepcopy=False)
            if not trials:  # a new study: the untuned configuration is its first trial
                study.enqueue_trial(untuned_params(setting), user_attrs={"untuned": True})
                trials = study.get_trials(deepcopy=False)
            running = [t for t in trials if t.state == optuna.trial.TrialState.RUNNING]
            failed = [t for t in trials if t.state == optuna.trial.TrialState.FAIL
                      and "retry_of" not in t.user_attrs and t.user_attrs.get("error") != "its process died"]  # fmt: skip
            if len(finished_trials(study)) + len(running) >= setting.trials:
                return mine
            if len(failed) >= MAX_FAILED_SHARE * setting.trials:
                raise UserError(
                    f"tune {setting.space['name']}: {len(failed)} trials failed (e.g. trial "
                    f"{failed[0].number}: {failed[0].user_attrs.get('error')}); fix the space or "
                    "the config, then rerun"
                )
            trial = study.ask()
            trial.set_user_attr("host", socket.gethostname())
            trial.set_user_attr("pid", os.getpid())
        mine += _run(study, trial, setting)


def _run(study: Any, trial: Any, setting: Setting) -> int:
    """One trial, told to the study: 1 when it finished (complete or pruned), else 0."""
    optuna = optuna_module()
    t0 = time.perf_counter()
    params = suggest(trial, setting.space["params"])

    def report(epoch: int, value: float) -> None:
        trial.report(value, epoch)
        if trial.should_prune():
            raise optuna.TrialPruned(f"pruned after epoch {epoch + 1} (val {value:.3f})")

    try:
        vals = run_trial(setting, trial.number, params, report)
    except optuna.TrialPruned:
        trial.set_user_attr("wall_s", time.perf_counter() - t0)
        study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        return 1
    except UserError as e:  # e.g. a learning rate that diverges: a failed trial, the search goes on
        trial.set_user_attr("error", str(e))
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return 0
    trial.set_user_attr("val_per_seed", vals)
    trial.set_user_attr("wall_s", time.perf_counter() - t0)
    study.tell(trial, sum(vals) / len(vals))
    return 1


# ---- the command --------------------------------------------------------------------------------
def startup_trials(trials: int, asked: int | None = None) -> int:
    """TPE's random start-up trials: ``asked``, or half the budget, at least 4 and at most 10
    (Optuna's own default is 10). With 4 of 16, one search drew the same batch size in all of its
    4 random trials and TPE never left it (``docs/reports/fair-comparison.md``)."""
    if asked is None:
        return max(4, min(10, trials // 2))
    if asked < 1:
        raise UserError(f"--startup-trials must be >= 1, got {asked}")
    return asked


def study_name(space: dict[str, Any], base: Config, budget: dict[str, Any], seeds: Sequence[int],
               trials: int, pruner: str, sampler_seed: int, startup: int = 4,
               prune_after: int = 3) -> str:  # fmt: skip
    """The space's name and a hash of everything its trials depend on."""
    from convitac.experiments.launch import _identity

    ident = [space, _identity(base), budget, list(seeds), trials, pruner, sampler_seed]
    if startup != 4:  # 4 was every study's before it could be set: their names stay as they were
        ident.append({"startup_trials": startup})
    if prune_after != 3:  # as for startup: 3 was every study's before it could be set
        ident.append({"prune_after": prune_after})
    blob = json.dumps(ident, sort_keys=True, default=str)
    return f"{space['name']}-{hashlib.sha1(blob.encode()).hexdigest()[:10]}"


def run_tune(
    spaces: Sequence[str | Path],
    data: str,
    seeds: Sequence[int],
    budget_name: str,
    out: str | Path,
    trials: int,
    overrides: dict[str, Any] | None = None,
    preset: str | None = None,
    launch: Launch | None = None,
    storage: str | None = None,
    pruner: str = "median",
    sampler_seed: int = 0,
    command: str | None = None,
    startup: int | None = None,
    prune_after: int | None = None,
) -> dict[str, Any]:
    """Tune every space with ``trials`` finished trials each; returns ``{space: best.json dict}``.

    ``startup``: TPE's random start-up trials (default :func:`startup_trials` of ``trials``).
    ``prune_after``: epochs every trial trains before the pruner may stop it (default
    :data:`PRUNE_AFTER`)."""
    from convitac.experiments.tables import base_config, load_budget

    optuna_module()
    if trials < 1:
        raise UserError(f"--trials must be >= 1, got {trials}")
    if pruner not in PRUNERS:
        raise UserError(f"--pruner must be one of {', '.join(PRUNERS)}, got {pruner!r}")
    startup = startup_trials(trials, startup)
    prune_after = PRUNE_AFTER if prune_after is None else prune_after
    if prune_after < 0:
        raise UserError(f"--prune-after must be >= 0, got {prune_after}")
    if not seeds:
        raise UserError("--seeds: at least one seed")
    launch = launch or Launch()
    if launch.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {launch.jobs}")
    out = Path(out)
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            raise UserError(f"--out {out}: {parent} is a file, not a directory")
    budget = load_budget(budget_name)
    base, base_name, over = base_config(data, budget, preset, overrides)
    loaded = [load_space(s) for s in spaces]
    names = [s["name"] for s in loaded]
    if len(set(names)) != len(names):
        raise UserError(f"search spaces must have distinct names, got {names}")
    url = storage or f"sqlite:///{(out / 'tune.db').resolve()}"
    settings = []
    for space in loaded:
        setting = Setting(
            space=space,
            base=base.to_dict(),
            budget=budget,
            seeds=list(seeds),
            out=str(out),
            trials=trials,
            study_name=study_name(
                space, base, budget, seeds, trials, pruner, sampler_seed, startup, prune_after
            ),
            storage=url,
            pruner=pruner,
            sampler_seed=sampler_seed,
            startup=startup,
            prune_after=prune_after,
        )
        setting.trial_config({}, seeds[0])  # the family and its base build a valid config
        given_and_searched(setting, overrides, (overrides or {}).get("model.name"))
        space = check_space(setting)
        if space is not setting.space:  # a narrower space is another study
            setting.space = space
            setting.study_name = study_name(
                space, base, budget, seeds, trials, pruner, sampler_seed, startup, prune_after
            )
        settings.append(setting)
    out.mkdir(parents=True, exist_ok=True)
    make_storage(url)  # a storage that cannot be opened is refused before the first trial
    results = {}
    for setting in settings:
        _workers(setting, launch)
        results[setting.space["name"]] = write_outputs(
            setting, base_name, over, budget_name, command
        )
    return results


def _workers(setting: Setting, launch: Launch) -> None:
    if launch.launcher == "submitit":
        from convitac.data.decode import optional_module

        submitit = optional_module("submitit", "cluster", "--launcher submitit")
        executor = submitit.AutoExecutor(
            folder=str(Path(setting.out) / "submitit" / "%j"), cluster=launch.cluster
        )
        if launch.cluster is None and executor.cluster != "slurm":
            print(
                f"note: --launcher submitit found no SLURM here: the {launch.jobs} worker(s) run on "
                f"this machine with submitit's {executor.cluster!r} executor"
            )
        params = {k: v for k, v in launch.slurm.items() if v is not None}
        timeout = params.pop("timeout_min", None)
        if executor.cluster in ("local", "debug") and timeout is None:
            from convitac.experiments.launch import LOCAL_TIMEOUT_MIN

            timeout = LOCAL_TIMEOUT_MIN
        executor.update_parameters(
            name="convitac-tune", **({"timeout_min": timeout} if timeout else {})
        )
        if executor.cluster == "slurm":
            executor.update_parameters(**{f"slurm_{k}": v for k, v in params.items()})
        handles = [executor.submit(work, setting, w, launch.threads) for w in range(launch.jobs)]
        for h in handles:
            h.result()
    elif launch.jobs == 1:
        work(setting, 0, launch.threads)
    else:
        import concurrent.futures

        from convitac.experiments.launch import worker_pool

        threads = launch.threads or max(1, (os.cpu_count() or launch.jobs) // launch.jobs)
        with worker_pool(launch.jobs) as pool:
            futures = [pool.submit(work, setting, w, threads) for w in range(launch.jobs)]
            for f in concurrent.futures.as_completed(futures):
                f.result()


def write_outputs(
    setting: Setting, base_name: str, over: dict[str, Any], budget_name: str, command: str | None
) -> dict[str, Any]:
    """``best.yaml``, ``best.json``, ``trials.csv``, ``intermediate.csv``, ``history.png``,
    ``importances.png``; their paths (the command's, the storage's, the configuration's files)
    relative to the project (:mod:`~convitac.experiments.paths`)."""
    from convitac.experiments.paths import relative_command, relative_storage, relative_values

    optuna = optuna_module()
    study = open_study(setting)
    space = setting.space
    folder = Path(setting.out) / space["name"]
    folder.mkdir(parents=True, exist_ok=True)
    done = finished_trials(study)
    complete = [t for t in done if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise UserError(f"tune {space['name']}: no trial completed (all pruned or failed)")
    best = max(complete, key=lambda t: (t.value, -t.number))
    overrides = dict(best.params)
    cfg = setting.trial_config(overrides, setting.seeds[0])
    saved = relative_values(cfg.to_dict())
    for key in PLACEMENT:
        saved["run"].pop(key, None)
    header = (
        f"# convitac tune: the best of {len(done)} finished trials of search space "
        f"{space['name']!r} (trial {best.number}, val accuracy {best.value:.4f}"
        f"{' mean over seeds ' + ' '.join(map(str, setting.seeds)) if len(setting.seeds) > 1 else ''})."
        f"\n# Its tuned keys: {json.dumps(overrides, sort_keys=True)}\n"
        f"# Seed {setting.seeds[0]}'s configuration; `convitac train --config THIS` reproduces its val.\n"
    )
    (folder / "best.yaml").write_text(
        header
        + yaml.safe_dump(
            {"description": f"tuned {space['name']} (convitac tune, trial {best.number})", **saved},
            sort_keys=False,
        )
    )
    counts: dict[str, int] = {}
    for t in study.get_trials(deepcopy=False):
        counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
    info = {
        "space": space["name"],
        "family": space["family"],
        "encoder": space.get("encoder"),
        "space_overrides": space.get("overrides") or {},
        "overrides": overrides,
        "value": best.value,
        "val_per_seed": best.user_attrs.get("val_per_seed"),
        "trial": best.number,
        "finished_trials": len(done),
        "trials": setting.trials,
        "states": counts,
        "seeds": setting.seeds,
        "budget": budget_name,
        "preset": base_name,
        "task": setting.base["data"]["task"],
        "preset_overrides": relative_values(over),
        "pruner": setting.pruner,
        "prune_after": setting.prune_after,
        "sampler": f"TPE (seed {setting.sampler_seed} + worker index, + a joining worker's "
        "trial count)",
        "startup_trials": setting.startup,
        "study_name": setting.study_name,
        "storage": relative_storage(setting.storage),
        "command": relative_command(command),
        "trial_s": sum(float(t.user_attrs.get("wall_s", 0.0)) for t in done),
    }
    (folder / "best.json").write_text(json.dumps(info, indent=2, default=str))
    _write_trials(study, folder / "trials.csv")
    _write_intermediate(study, folder / "intermediate.csv")
    _plots(study, folder)
    return info


def _write_trials(study: Any, path: Path) -> None:
    trials = study.get_trials(deepcopy=False)
    keys = sorted({k for t in trials for k in t.params})
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["number", "state", "value", "epochs_reported", "wall_s", "error", *keys])
        for t in trials:
            w.writerow(
                [t.number, t.state.name, t.value, len(t.intermediate_values),
                 t.user_attrs.get("wall_s"), t.user_attrs.get("error", ""),
                 *[t.params.get(k) for k in keys]]
            )  # fmt: skip


def _write_intermediate(study: Any, path: Path) -> None:
    """One row per trial and reported epoch: ``number, state, step, value``."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["number", "state", "step", "value"])
        for t in study.get_trials(deepcopy=False):
            for step, value in sorted(t.intermediate_values.items()):
                w.writerow([t.number, t.state.name, step, value])


def _plots(study: Any, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna.visualization.matplotlib as ovm

    with contextlib.suppress(Exception), _quiet():
        ax = ovm.plot_optimization_history(study)
        ax.set_ylabel("val accuracy (the objective)")
        ax.legend(loc="lower right", fontsize=7)
        fig: Any = ax.figure
        fig.set_size_inches(6, 3.6)
        fig.tight_layout()
        fig.savefig(folder / "history.png", dpi=110)
    plt.close("all")
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    try:
        import optuna

        with _quiet():
            imp = optuna.importance.get_param_importances(study)
        names = list(imp)[::-1]
        ax.barh(names, [imp[n] for n in names])
        ax.set_xlabel("importance (fANOVA, normalised)")
    except (RuntimeError, ValueError) as e:  # too few complete trials, or one parameter value
        ax.text(0.5, 0.5, f"no importances: {e}", ha="center", va="center", wrap=True, fontsize=8)
        ax.set_axis_off()
    ax.set_title(f"{study.study_name}: parameter importances", fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "importances.png")
    plt.close(fig)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


__all__ = ["load_space", "run_tune", "work"]
