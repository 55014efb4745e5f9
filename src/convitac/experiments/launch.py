"""Cells of an experiment as jobs: their keys, what each computes, and where they run.

``study`` and ``tables`` both describe their work as :class:`Job` objects: a *Stage 1* (the
contrastive encoder of a seed, or a self-supervised baseline's pretraining) and the *cells* that
need it (one Stage-2 training or one linear probe each). A job's ``key`` hashes everything its
result depends on, so a result computed under another configuration is never reused. Jobs run

* ``launcher="local"``: in this process (``jobs=1``) or in ``jobs`` worker processes, each
  limited to its share of the CPU threads;
* ``launcher="submitit"``: one submitit job each (SLURM on a cluster; its ``local`` and ``debug``
  executors elsewhere), Stage 1 first, then the cells that depend on it.

Every job writes its result to the :class:`~convitac.experiments.store.ResultStore` of ``out``
after claiming it, so concurrent workers compute each job once, and a rerun after a crash or a
killed job computes only what is missing.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from convitac.config import Config, config_from_dict
from convitac.errors import UserError
from convitac.experiments.store import ResultStore

# Keys of a run's config that say where and how it is written, not what it computes.
PLACEMENT = ("name", "out_dir", "progress", "resume", "overwrite")
# where things are stored or how many processes make them: not what a cell computes (the cache
# holds the same frames wherever it is; loader and renderer processes give the same samples)
STORAGE = {"data": ("cache", "num_workers"), "synthetic": ("cache", "workers")}
LAUNCHERS = ("local", "submitit")
# Options whose meaning changed after cells had been stored under them, with the revision of that
# meaning. A config that sets one away from its default hashes the revision into its key, so a
# store made before the change (a committed ``cells/`` folder copied back to resume a study) trains
# such a cell again instead of returning the old method's result; a config that leaves every listed
# option at its default keeps the key it always had. Raise the number when a change to what an
# option computes should invalidate stored cells; list an option once it first changes, at 2
# (revision 1, an option's first meaning, hashes nothing: the keys it was stored under).
KEY_REVISIONS: dict[str, int] = {
    # 2: OGM-GE as its Eq. 10 and released code (coefficient 1 - tanh(alpha rho), noise on both
    # encoders, weight matrices and kernels only; 96435e5). 1 was 1 - tanh(alpha (rho - 1)).
    "train.ogm_alpha": 2,
}
LOCAL_TIMEOUT_MIN = 24 * 60  # submitit's local / debug executors without --slurm.timeout_min


def _identity(cfg: Config) -> dict[str, dict[str, Any]]:
    """Per section, the config values that differ from the defaults (so a key added later at its
    default keeps every hash), without where the run is written or where its data is cached."""
    d, base = cfg.to_dict(), Config().to_dict()
    skip = {"run": PLACEMENT, **STORAGE}
    return {
        section: {
            k: v
            for k, v in values.items()
            if k not in skip.get(section, ()) and base.get(section, {}).get(k) != v
        }
        for section, values in d.items()
        if isinstance(values, dict)
    }


def _revisions(ident: dict[str, dict[str, Any]]) -> dict[str, int]:
    """The :data:`KEY_REVISIONS` of the options ``ident`` sets away from their defaults."""
    return {
        name: rev
        for name, rev in KEY_REVISIONS.items()
        if rev > 1 and name.split(".", 1)[1] in ident.get(name.split(".", 1)[0], {})
    }


def config_key(cfg: Config, *parts: Any) -> str:
    """The hash of :func:`_identity`, of ``parts`` and of the revisions of the options it sets
    (:data:`KEY_REVISIONS`; nothing is added when it sets none, so such keys never moved)."""
    ident = _identity(cfg)
    revisions = _revisions(ident)
    extra = [{"revisions": revisions}] if revisions else []
    blob = json.dumps([ident, *parts, *extra], sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def stage1_key(cfg: Config) -> str:
    """What a ConViTac Stage 1 depends on: every data and synthetic setting (the pairs it sees),
    the contrastive section, the token grid, the seed and the precision. Not the task, the
    Stage-2 schedule or the labelled fraction: Stage 1 uses no labels. Values at their default are
    left out, as in :func:`config_key`, so every pretrained encoder stays valid when a setting is
    added later."""
    ident = _identity(cfg)
    read = {
        "data": {k: v for k, v in ident["data"].items() if k != "task"},
        "synthetic": ident["synthetic"],
        "contrastive": ident["contrastive"],
    }
    keep: dict[str, Any] = {
        **read,
        "token_grid": cfg.model.token_grid,
        "seed": cfg.run.seed,
        "precision": cfg.run.precision,
    }
    revisions = _revisions(read)
    if revisions:  # the options Stage 1 reads whose meaning changed (none so far)
        keep["revisions"] = revisions
    blob = json.dumps(keep, sort_keys=True, default=str)
    return "s1-" + hashlib.sha1(blob.encode()).hexdigest()[:12]


def ssl_key(cfg: Config) -> str:
    """A self-supervised baseline's pretraining does not depend on the task or the probe."""
    c = copy.deepcopy(cfg)
    c.data.task = "material"
    c.probe = type(c.probe)()
    c.train.label_fraction = 1.0
    return "ssl-" + config_key(c, "ssl")


@dataclass
class Job:
    """One unit of work. ``kind``: ``stage1`` | ``ssl`` | ``train`` | ``probe``; ``needs``: the
    key of the Stage 1 it depends on; ``config`` is ``Config.to_dict()`` (plain, picklable)."""

    key: str
    kind: str
    config: dict[str, Any]
    needs: str | None = None
    name: str = ""  # run directory under out/runs


def needs_stage1(cfg: Config) -> bool:
    """Whether a cell conditions on a Stage-1 encoder (ConViTac with CEC from Stage 1)."""
    from convitac.models.baselines import base_name

    return (
        base_name(cfg.model.name) is None
        and cfg.model.conditioning != "none"
        and cfg.model.conditioning_source == "stage1"
    )


def kind_of(cfg: Config) -> str:
    from convitac.models.baselines import SSL_BASELINES, base_name

    return "probe" if base_name(cfg.model.name) in SSL_BASELINES else "train"


def jobs_for(cfg: Config, name: str) -> list[Job]:
    """The job of one cell and the Stage 1 it needs (if any), in that order reversed: Stage 1
    first. Duplicates across cells are removed by :func:`execute` (same key, one job)."""
    key = config_key(cfg)
    out: list[Job] = []
    needs = None
    kind = kind_of(cfg)
    seed = cfg.run.seed
    if kind == "probe":
        needs = ssl_key(cfg)
        out.append(Job(needs, "ssl", cfg.to_dict(), name=f"seed{seed}/{needs}"))
    elif needs_stage1(cfg):
        needs = stage1_key(cfg)
        out.append(Job(needs, "stage1", cfg.to_dict(), name=f"seed{seed}/{needs}"))
    out.append(Job(key, kind, cfg.to_dict(), needs, f"{name}-{key[:8]}"))
    return out


# ---- computing one job ------------------------------------------------------------------------
_SPLITS: dict[str, Any] = {}  # the data of the last seed in this process (built once per seed)


def _splits(cfg: Config) -> dict[str, Any]:
    from convitac.data import create_dataset

    key = json.dumps([vars(cfg.data), vars(cfg.synthetic)], sort_keys=True, default=str)
    if key not in _SPLITS:
        _SPLITS.clear()
        _SPLITS[key] = create_dataset(cfg)
    return _SPLITS[key]


def _metrics(res: dict[str, Any]) -> dict[str, Any]:
    from convitac.engine.modality import reliance_columns
    from convitac.experiments.stats import not_trained

    return {
        "val_accuracy": res["val"]["accuracy"] if res.get("val") else None,
        "val_macro_f1": res["val"]["macro_f1"] if res.get("val") else None,
        "test_accuracy": res["test"]["accuracy"] if res.get("test") else None,
        "test_macro_f1": res["test"]["macro_f1"] if res.get("test") else None,
        "test_chance": res["test"]["chance"] if res.get("test") else None,
        "best_epoch": res.get("best_epoch"),
        "epochs_run": res.get("epochs_run"),
        "train_samples": res.get("train_samples"),
        "params_mib": res.get("params_mib"),
        "trainable_mib": res.get("trainable_mib"),
        "best_test_over_epochs": res.get("best_test_over_epochs"),
        # the cell's own mark: its best epoch in the first tenth of its run (it did not train)
        "not_trained": not_trained(res.get("best_epoch"), res.get("epochs_run")),
        **reliance_columns(res.get("reliance")),
        **reliance_columns(res.get("val_reliance"), "val_"),
    }


# Stage 1's val score kept in its row and in the rows of the cells that use its encoder
# (:func:`convitac.engine.pretrain.stage1_val_score`; ``stage1_not_trained`` beside them).
STAGE1_SCORE = (
    "val_nt_xent",
    "val_nt_xent_chance",
    "val_top1",
    "val_label_top1",
    "val_perm_p",
    "val_captured",
    "val_label_captured",
)


def refuse_distributed_cells(cfg: Config, command: str) -> None:
    """``study``, ``tables`` and ``tune`` train each cell in one process: refuse, before anything
    runs, a config or an environment that asks for a distributed cell.

    Under ``--run.devices N --run.strategy ddp`` Fabric would start N - 1 more processes that
    rerun the whole command, each waiting on the other's cell in the store while rank 0's cell
    waits for them in DDP's set-up: a hang. ``run.devices auto`` is taken as one device per cell
    (:func:`compute`), so a many-GPU machine does not start DDP behind a study either."""
    devices = str(cfg.run.devices).strip()
    many = (devices.isdigit() and int(devices) > 1) or "," in devices or devices == "-1"
    if many or cfg.run.num_nodes > 1:
        what = f"--run.devices {devices}" if many else f"--run.num_nodes {cfg.run.num_nodes}"
        raise UserError(
            f"{what}: `convitac {command}` trains each cell in one process (a distributed cell "
            "would rerun the whole command on every rank and hang); run cells side by side with "
            "--jobs N (or --launcher submitit on a cluster), or train one model over several "
            f"devices with `convitac train {what}`"
        )
    world = os.environ.get("WORLD_SIZE", "1")
    if world.isdigit() and int(world) > 1:
        raise UserError(
            f"`convitac {command}` was started under a distributed launcher (WORLD_SIZE={world}): "
            "each rank would run every cell; start it as one process and use --jobs N for "
            "parallel cells"
        )


def compute(job: Job, out: Path) -> dict[str, Any]:
    """Run ``job`` (its Stage 1 must be in the store) and return its result row."""
    from convitac.engine.pretrain import pretrain
    from convitac.engine.probe import probe
    from convitac.engine.train import train

    cfg = config_from_dict(job.config)
    cfg.run.out_dir = str(out / "runs")
    cfg.run.name = job.name
    cfg.run.resume = None
    cfg.run.overwrite = True  # a cell interrupted earlier is rerun from the start
    if str(cfg.run.devices).strip() == "auto":  # one device per cell (refuse_distributed_cells)
        cfg.run.devices = "1"
    splits = _splits(cfg)
    t0 = time.perf_counter()
    store = ResultStore(out)
    needed = store.get(job.needs) if job.needs else None
    if job.needs and needed is None:
        raise RuntimeError(f"job {job.key} needs {job.needs}, which is not in {out} yet")
    row: dict[str, Any] = {"kind": job.kind, "model": cfg.model.name, "task": cfg.data.task}
    if job.kind == "stage1":
        stage1 = pretrain(cfg, splits)
        row["path"] = str(stage1["encoder"])
        row |= {f"stage1_{k}": stage1.get(k) for k in STAGE1_SCORE}
        row["stage1_not_trained"] = bool(stage1.get("not_trained"))
        row["stage1_transductive"] = bool(stage1.get("transductive"))
    elif job.kind == "ssl":
        row["path"] = str(pretrain(cfg, splits)["run_dir"])
    elif job.kind == "probe":
        assert needed is not None
        row |= _metrics(probe(cfg, needed["path"], splits))
    else:
        encoder = needed["path"] if needed else None
        row |= _metrics(train(cfg, encoder, splits))
        row["stage1_s"] = float(needed["wall_s"]) if needed else 0.0
        if needed and needed.get("kind") == "stage1":  # the encoder it conditioned on: trained?
            # (None where the Stage-1 row predates the score: unknown, not trained or untrained)
            row |= {f"stage1_{k}": needed.get(f"stage1_{k}") for k in STAGE1_SCORE}
            row["stage1_not_trained"] = needed.get("stage1_not_trained")
            row["stage1_transductive"] = bool(needed.get("stage1_transductive"))
    row["wall_s"] = time.perf_counter() - t0
    row["seed"] = cfg.run.seed
    return row


def finished(store: ResultStore, job: Job) -> bool:
    """``job``'s row is in the store and, for a pretraining job, the weights it points to are on
    this machine: a store restored elsewhere (``docs/results/*/cells/``) keeps its Stage-1 rows
    but not their files, and a cell that needs one then reruns it instead of failing. The row's
    ``path`` is relative to the store's folder (an older row's absolute), and
    :meth:`ResultStore.get` joins it to that folder, not to the working directory."""
    row = store.get(job.key)
    if row is None:
        return False
    return job.kind not in ("stage1", "ssl") or Path(str(row.get("path", ""))).exists()


def run_one(job: Job, out: str | Path, threads: int | None = None) -> str:
    """Claim, compute and store ``job`` (a worker's entry point); returns what happened.

    ``threads`` sets torch's CPU threads for the job (results are bitwise reproducible for a
    given thread count, whichever launcher runs the job)."""
    out = Path(out)
    if threads:
        import torch

        torch.set_num_threads(threads)
    store = ResultStore(out)
    if finished(store, job):
        return "done"
    with store.claimed(job.key) as mine:
        if not mine:
            return "claimed"  # another worker computes it
        if finished(store, job):  # finished between the check and the claim
            return "done"
        store.put(job.key, compute(job, out))
    return "computed"


# ---- running many -------------------------------------------------------------------------------
@dataclass
class Launch:
    """Where the jobs run: ``launcher`` local or submitit, ``jobs`` local worker processes, and
    the submitit executor's settings (``cluster``: None for auto-detect, ``local``, ``debug``)."""

    launcher: str = "local"
    jobs: int = 1
    cluster: str | None = None
    slurm: dict[str, Any] = field(default_factory=dict)
    threads: int | None = None  # CPU threads per job (default: this machine's share per worker)


def preflight_jobs(jobs: Sequence[Job]) -> None:
    """:func:`~convitac.engine.preflight.preflight` of each job still to run, before the first
    one starts: a cell's bad model argument is refused before any world is generated or any
    Stage 1 trains (a study's encoder took minutes before the cell that could not use it)."""
    from convitac.engine.preflight import preflight

    seen: set[str] = set()
    for j in jobs:
        if j.kind == "probe":  # a linear probe on a pretrained export: its SSL job is checked
            continue
        command = "cell" if j.kind == "train" else "pretrain"
        key = command + json.dumps(j.config, sort_keys=True, default=str)
        if key not in seen:
            seen.add(key)
            cfg = config_from_dict(j.config)
            try:
                preflight(cfg, command)
            except UserError as e:
                raise UserError(f"{j.name or j.kind}: {e}") from None


def execute(
    jobs: Sequence[Job],
    out: str | Path,
    launch: Launch | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ResultStore:
    """Run every job not yet in the store: all Stage 1 jobs, then every cell. Returns the store."""
    launch = launch or Launch()
    if launch.launcher not in LAUNCHERS:
        raise UserError(f"--launcher must be one of {LAUNCHERS}, got {launch.launcher!r}")
    if launch.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {launch.jobs}")
    out = Path(out)
    store = ResultStore(out)
    unique: dict[str, Job] = {}
    for j in jobs:
        unique.setdefault(j.key, j)
    first = [j for j in unique.values() if j.kind in ("stage1", "ssl")]
    rest = [j for j in unique.values() if j.kind not in ("stage1", "ssl")]
    total = len(unique)
    preflight_jobs([j for j in unique.values() if j.key not in store])
    # a pretraining job whose weights are gone (a store restored on another machine) reruns
    # only when a cell still to compute needs it
    wanted = {j.needs for j in rest if j.needs and j.key not in store}

    def pending(j: Job) -> bool:
        return j.key not in store or (j.key in wanted and not finished(store, j))

    done = [sum(not pending(j) for j in unique.values())]
    if progress:
        progress(done[0], total)
    for phase in (first, rest):
        todo = [j for j in phase if pending(j)]
        if not todo:
            continue
        if launch.launcher == "submitit":
            _run_submitit(todo, out, launch)
        elif launch.jobs == 1:
            for j in todo:
                run_one(j, out, launch.threads)
                done[0] += 1
                if progress:
                    progress(done[0], total)
        else:
            _run_processes(todo, out, launch, lambda: _tick(done, total, progress))
        missing = [j.key for j in phase if pending(j)]
        if missing:
            wait_for_others(store, [j for j in phase if pending(j)], out, launch)
            missing = [j.key for j in phase if pending(j)]
        if missing:
            raise UserError(
                f"{len(missing)} job(s) did not finish (e.g. {missing[0]}); rerun the same command "
                "to compute only what is missing"
            )
        done[0] = sum(not pending(j) for j in unique.values())
        if progress:
            progress(done[0], total)
    return store


WAIT_POLL_S = 5.0


def wait_for_others(store: ResultStore, jobs: list[Job], out: Path, launch: Launch) -> None:
    """Jobs another live process has claimed (a second ``study`` on the same ``--out``): wait for
    them, saying so, and compute any whose claim goes stale meanwhile; nothing is computed twice."""
    held = {j.key: store.holder(j.key) for j in jobs}
    if not any(h is not None for h in held.values()):
        return
    owners = sorted({f"{h.get('host', '?')}:{h.get('pid', '?')}" for h in held.values() if h})
    print(
        f"{sum(h is not None for h in held.values())} job(s) in {out} are being computed by "
        f"another process ({', '.join(owners)}): waiting for them (Ctrl-C is safe; a rerun "
        "picks up whatever is finished)"
    )
    while True:
        left = [j for j in jobs if j.key not in store]
        if not left:
            return
        free = [j for j in left if store.holder(j.key) is None]
        if len(free) == len(left):  # nobody holds what is left: this process computes it
            for j in free:
                run_one(j, out, launch.threads)
            return
        time.sleep(WAIT_POLL_S)


def _tick(done: list[int], total: int, progress: Callable[[int, int], None] | None) -> None:
    done[0] += 1
    if progress:
        progress(done[0], total)


def die_with_parent(parent: int) -> None:
    """A worker process's initializer: on Linux the kernel kills it when its parent dies (a
    ``kill -9`` of ``study``, ``tables`` or ``tune`` leaves no orphan computing on); elsewhere it
    exits at once if the parent is already gone."""
    import signal
    import sys

    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)


def worker_pool(workers: int) -> Any:
    """``workers`` spawned processes that die with this one (:func:`die_with_parent`)."""
    import concurrent.futures
    import multiprocessing

    return concurrent.futures.ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=die_with_parent,
        initargs=(os.getpid(),),
    )


def _run_processes(todo: list[Job], out: Path, launch: Launch, tick: Callable[[], None]) -> None:
    """``launch.jobs`` spawned processes, each with an equal share of this machine's threads."""
    import concurrent.futures

    workers = launch.jobs
    threads = launch.threads or max(1, (os.cpu_count() or workers) // workers)
    with worker_pool(workers) as pool:
        futures = [pool.submit(run_one, j, str(out), threads) for j in todo]
        for f in concurrent.futures.as_completed(futures):
            f.result()  # a failed job fails the run (its error, its traceback)
            tick()


def _run_submitit(todo: list[Job], out: Path, launch: Launch) -> None:
    """One submitit job per job; waits for all (the next phase depends on this one)."""
    from convitac.data.decode import optional_module

    submitit = optional_module("submitit", "cluster", "--launcher submitit")
    executor = submitit.AutoExecutor(folder=str(out / "submitit" / "%j"), cluster=launch.cluster)
    if launch.cluster is None and executor.cluster != "slurm":
        print(
            f"note: --launcher submitit found no SLURM here (no sbatch): the jobs run on this "
            f"machine with submitit's {executor.cluster!r} executor, at most {max(1, launch.jobs)} "
            "at a time (--cluster slurm to insist on SLURM)"
        )
    params = {k: v for k, v in launch.slurm.items() if v is not None}
    timeout = params.pop("timeout_min", None)
    if timeout is None and executor.cluster in ("local", "debug"):
        # submitit's local executor kills a job after 2 minutes unless told otherwise: a cell on a
        # busy machine takes longer (SLURM keeps its partition's default)
        timeout = LOCAL_TIMEOUT_MIN
    extra = {f"slurm_{k}": v for k, v in params.items()}
    executor.update_parameters(name="convitac", **({"timeout_min": timeout} if timeout else {}))
    if executor.cluster == "slurm":
        executor.update_parameters(**extra)
    # SLURM queues what it cannot run yet; submitit's local executors start every job at once
    # (150 processes on a laptop ran it out of memory), so there at most --jobs run together
    wave = len(todo) if executor.cluster not in ("local", "debug") else max(1, launch.jobs)
    for start in range(0, len(todo), max(1, wave)):
        handles = [
            executor.submit(run_one, j, str(out), launch.threads)
            for j in todo[start : start + wave]
        ]
        for h in handles:
            h.result()
