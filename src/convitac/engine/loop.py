"""The one training loop, shared by Stage 1, Stage 2 and every model.

Lightning Fabric supplies devices, precision and the distributed strategy (DDP, FSDP, torchrun,
SLURM); the loop itself is plain and reads top to bottom: for each epoch, for each batch, a
``step_fn`` returns the loss, Fabric runs backward, the optimizer and schedule step, metrics go to
``metrics.jsonl``, and checkpoints are written atomically with every RNG state.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, cast

import torch
from lightning_fabric import Fabric
from tqdm import tqdm

from convitac.config import Config, RunConfig
from convitac.data.loader import BatchLoader
from convitac.engine.checkpoint import atomic_save, load_checkpoint, rng_state, set_rng_state
from convitac.engine.evaluate import precision_dtype
from convitac.errors import UserError, read_text
from convitac.version import __version__


def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 matrix instructions (AVX-512 BF16 or AMX)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(run: RunConfig, accelerator: str) -> str:
    if run.precision != "auto":
        return run.precision
    if accelerator == "cuda":
        return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"
    if accelerator == "cpu":
        return "bf16-mixed" if cpu_has_bf16() else "32-true"
    return "32-true"


def autocast_dtype(fabric: Fabric) -> torch.dtype | None:
    """The autocast dtype Fabric's precision plugin uses, for code that runs outside the wrapper."""
    return precision_dtype(getattr(fabric._precision, "precision", ""))


def _devices(text: str) -> int | str | list[int]:
    text = text.strip()
    if text == "auto" or text == "-1":
        return text if text == "auto" else -1
    if "," in text:
        return [int(x) for x in text.split(",") if x]
    return int(text)


def speed_options(model: torch.nn.Module, run: RunConfig, fabric: Fabric) -> str:
    """Apply ``run.attention`` (per device, dtype and phase), ``run.sync_batchnorm`` (under DDP)
    and ``run.compile`` to a model about to be trained; returns the attention kernel chosen."""
    from convitac.models.speed import (
        attention_kernel,
        maybe_compile,
        set_attention,
        set_patch_embed,
    )

    kernel = attention_kernel(run.attention, fabric.device.type, autocast_dtype(fabric), True)
    set_attention(model, kernel, include_cec=run.attention != "auto")
    if fabric.device.type == "cpu":  # measured faster there (benchmarks/bench_paper_scale.py)
        set_patch_embed(model, "matmul")
    if run.sync_batchnorm and fabric.world_size > 1:  # in place: the top module is never a BN
        torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    maybe_compile(model, run.compile)
    return kernel


def transductive(cfg: Any, command: str) -> bool:
    """Whether a run is, or conditions on, a Stage 1 pretrained on the val and test pairs too
    (``contrastive.transductive``; a Stage-2 run takes its Stage 1's contrastive settings)."""
    if not getattr(cfg.contrastive, "transductive", False):
        return False
    if command == "pretrain":
        return True
    m = cfg.model
    return m.conditioning != "none" and m.conditioning_source == "stage1"


def check_run(run: RunConfig) -> str:
    """Refuse what Fabric would refuse or mishandle (no data needed); returns the accelerator
    ``auto`` resolves to. :func:`setup_fabric` and the preflight both call it."""
    accelerator = run.accelerator
    if accelerator == "auto":
        accelerator = "cuda" if torch.cuda.is_available() else "cpu"
    if accelerator in ("cuda", "gpu") and not torch.cuda.is_available():
        raise UserError(
            f"--accelerator {accelerator}: no CUDA device is visible to torch on this machine (use "
            "--accelerator cpu or auto)"
        )
    if accelerator == "mps" and not torch.backends.mps.is_available():
        raise UserError(
            "--accelerator mps: Apple's Metal backend is not available on this machine (use "
            "--accelerator cpu or auto)"
        )
    if run.strategy == "ddp_spawn":
        raise UserError(
            "--run.strategy ddp_spawn is refused: it needs the whole training run as one function "
            "to spawn, and convitac's commands launch their processes first (torchrun, SLURM, or "
            "--run.devices N with --run.strategy ddp, which starts the other processes itself)"
        )
    if run.strategy == "fsdp":
        raise UserError(
            "--run.strategy fsdp is refused: convitac writes checkpoints and exports from rank 0's "
            "full state dict, and FSDP shards the parameters (a state dict becomes a collective "
            "of every rank); every model here fits one device (ConViTac-S/16 trains in well "
            "under 1 GiB of weights and optimizer state), so use --run.strategy ddp"
        )
    if run.sync_batchnorm and accelerator == "cpu":
        raise UserError(
            "--run.sync_batchnorm true needs GPUs: torch's SyncBatchNorm runs on CUDA/XPU only; on "
            "CPU each rank's BatchNorm uses its own batch (the default, as in PyTorch DDP)"
        )
    return accelerator


def setup_fabric(run: RunConfig) -> Fabric:
    """Build and launch Fabric from the run config (precision ``auto`` picks bf16 where it pays)."""
    accelerator = check_run(run)
    fabric = Fabric(
        accelerator=accelerator,
        devices=_devices(run.devices),
        num_nodes=run.num_nodes,
        strategy=run.strategy,
        precision=resolve_precision(run, accelerator),  # type: ignore[arg-type]
    )
    fabric.launch()
    fabric.seed_everything(run.seed + fabric.global_rank, verbose=False)
    return fabric


def git_sha() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


# Keys a resumed run may change: where and how it runs, not what it computes (the seed is part of
# what it computes: another seed trains another model).
RESUMABLE_CHANGES = ("run.", "data.num_workers")
IDENTITY_RUN_KEYS = ("run.seed",)
# What makes a directory hold a previous run: something a run produced that took time to make.
RUN_PRODUCTS = ("last.ckpt", "best.ckpt", "contrastive_encoder.safetensors", "export")
# What a run writes before its first checkpoint (removed when such a run is started again; a
# lone best.ckpt is one: its epoch never reached last.ckpt).
RUN_PREAMBLE = (
    "config.yaml",
    "run.json",
    "weights.json",
    "metrics.jsonl",
    "metrics.csv",
    "best.ckpt",
)


def config_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two config dicts (run placement keys aside)."""
    out = []
    for section in sorted(set(saved) | set(wanted)):
        a, b = saved.get(section) or {}, wanted.get(section) or {}
        for key in sorted(set(a) | set(b)):
            dotted = f"{section}.{key}"
            if dotted.startswith(RESUMABLE_CHANGES) and dotted not in IDENTITY_RUN_KEYS:
                continue
            if a.get(key) != b.get(key):
                out.append(f"{dotted} (saved {a.get(key)!r}, now {b.get(key)!r})")
    return out


def holds_run(path: Path) -> bool:
    """Whether ``path`` holds a previous run's products (a checkpoint, an encoder, an export).

    A ``best.ckpt`` alone is not one: a run killed (or out of disk) between its first epoch's
    best checkpoint and that epoch's ``last.ckpt`` has nothing to resume from, and is started
    again like a run that never reached a checkpoint."""
    found = [name for name in RUN_PRODUCTS if (path / name).exists()]
    return bool(found) and found != ["best.ckpt"]


def aside_path(path: Path) -> Path:
    """Where ``--run.overwrite`` keeps the old run until the new one has its first checkpoint."""
    return path.with_name(f".{path.name}.replaced")


def recover_interrupted_overwrite(path: Path, say: Callable[[str], None] = print) -> None:
    """Undo an overwrite that was killed before the new run wrote a checkpoint.

    The old run was set aside (:func:`aside_path`); if the new one never got as far as a
    checkpoint, the old one is put back. If it did, the old one is deleted as planned.
    """
    aside = aside_path(path)
    if not aside.is_dir():
        return
    if path.is_dir() and holds_run(path):
        shutil.rmtree(aside)
        return
    if path.is_dir():
        shutil.rmtree(path)
    aside.replace(path)
    say(f"note: restored {path}, which an interrupted --run.overwrite had set aside")


def check_run_dir(cfg: Config, path: Path) -> None:
    """Refuse to reuse a run directory by accident; a resume must ask for the same run.

    Called before anything is written, so a refused or failing rerun leaves the old run intact.
    A directory that holds no checkpoint, encoder or export (a run that failed or was killed
    before its first checkpoint) is not a previous run: it may be started again.
    """
    import yaml

    if path.exists() and not path.is_dir():
        raise UserError(f"run directory {path} exists and is a file")
    for parent in path.parents:  # --run.out_dir beneath a file
        if parent.exists() and not parent.is_dir():
            raise UserError(f"run directory {path}: {parent} is a file, not a directory")
    saved_file = path / "config.yaml"
    if cfg.run.resume == "last" and not (path / "last.ckpt").is_file():
        raise UserError(
            f"--run.resume last: {path} holds no checkpoint to continue from (the run stopped "
            "before its first last.ckpt, or never ran): start it again without --run.resume, "
            "which starts it over"
        )
    if cfg.run.resume and saved_file.is_file():
        saved = yaml.safe_load(read_text(saved_file)) or {}
        diff = config_differences(saved, cfg.to_dict())
        if diff:
            raise UserError(
                f"--run.resume: {path} was run with another configuration; differing keys: "
                + "; ".join(diff)
            )
    elif holds_run(path) and not cfg.run.overwrite:
        raise UserError(
            f"run directory {path} holds a previous run: pass --run.resume last to continue it, "
            "--run.overwrite true to replace it, or choose another --run.name"
        )


# CEC's inference-cost settings: a preset may set them for ConViTac (the demo's cheap CEC); a
# baseline trained from that preset runs without them, and its run records null
CEC_INFERENCE_KEYS = ("cec_frames", "cec_image_size")


def record_inputs(cfg: Config, sample: dict[str, Any], say: Callable[[str], None] = print) -> None:
    """Make ``cfg`` say what the data gives and what the model uses: a folder's rows fix their own
    frame counts, so a ``data.vision_frames`` that does not apply is replaced (with a note) before
    it is recorded; so are CEC's ``model.cec_frames`` / ``cec_image_size`` for a baseline."""
    from convitac.data.tasks import touch_streams

    streams = touch_streams(cfg.data)  # tactile sensors whose frames one sample concatenates
    got = {
        "vision_frames": int(sample["vision"].shape[0]),
        "touch_frames": int(sample["touch"].shape[0]) // streams,
    }
    for key, value in got.items():
        if getattr(cfg.data, key) != value:
            say(
                f"note: data.{key} {getattr(cfg.data, key)} does not apply to {cfg.data.dataset} "
                f"data, whose samples have {value}; recorded as {value}"
            )
            setattr(cfg.data, key, value)
    from convitac.models.baselines import base_name

    if base_name(cfg.model.name):  # a baseline has no CEC: a preset's CEC setting does not apply
        for key in CEC_INFERENCE_KEYS:
            if getattr(cfg.model, key) is not None:
                say(
                    f"note: model.{key} {getattr(cfg.model, key)} is CEC's setting and "
                    f"{cfg.model.name} has no CEC; recorded as null"
                )
                setattr(cfg.model, key, None)


class RunDir:
    """A self-describing run directory: resolved config, version, git SHA, metrics.

    Create it once everything has been validated (config, data, model): the constructor checks
    the directory (:func:`check_run_dir`) before it writes ``config.yaml`` and ``run.json``.
    With ``--run.overwrite`` the previous run is moved aside, not deleted: it is deleted when
    the new run writes its first checkpoint (:meth:`checkpoint_written`) and put back if the
    new run fails before that (:meth:`abandon`, or on the next start after a kill).
    Every rank constructs it; rank 0 writes, and the others wait until the directory exists.
    """

    def __init__(self, cfg: Config, command: str, fabric: Fabric | None = None) -> None:
        if cfg.run.resume == "last" and not cfg.run.name:
            raise UserError("--run.resume last needs --run.name: the run directory to continue")
        name = cfg.run.name or f"{command}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
        self.path = Path(cfg.run.out_dir) / name
        self.is_main = fabric is None or fabric.is_global_zero
        self.metrics_file = self.path / "metrics.jsonl"
        self.aside: Path | None = None
        if self.is_main:
            recover_interrupted_overwrite(self.path)
            check_run_dir(cfg, self.path)
            if not cfg.run.resume and self.path.is_dir():
                if holds_run(self.path):  # --run.overwrite: keep the old run until a checkpoint
                    self.aside = aside_path(self.path)
                    self.path.replace(self.aside)
                else:  # a run that never reached a checkpoint: start it again from nothing
                    for old in RUN_PREAMBLE:
                        (self.path / old).unlink(missing_ok=True)
            self.path.mkdir(parents=True, exist_ok=True)
            cfg.save(self.path / "config.yaml")
            meta = {
                "command": command,
                "version": __version__,
                "git_sha": git_sha(),
                "torch": torch.__version__,
                "started": datetime.now().isoformat(timespec="seconds"),
                "world_size": fabric.world_size if fabric else 1,
                "precision": str(getattr(fabric._precision, "precision", "")) if fabric else "",
            }
            if transductive(cfg, command):  # a Stage 1 that saw the val and test pairs
                meta["transductive"] = True
            record = self.path / "run.json"
            if cfg.run.resume and record.is_file():  # the run's own record stays; resumes append
                before: Any = None
                try:
                    before = json.loads(record.read_text(encoding="utf-8"))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    pass
                if isinstance(before, dict):
                    meta = {**before, "resumes": [*before.get("resumes", []), meta]}
            record.write_text(json.dumps(meta, indent=2))
        if fabric is not None:
            fabric.barrier()  # the other ranks read and write in the directory rank 0 made

    def checkpoint_written(self) -> None:
        """The new run has a checkpoint: the run it replaced can go."""
        if self.aside is not None:
            shutil.rmtree(self.aside, ignore_errors=True)
            self.aside = None

    def abandon(self) -> None:
        """The new run failed before its first checkpoint: put the replaced run back."""
        if self.aside is None or not self.is_main:
            return
        if holds_run(self.path):  # it got as far as a checkpoint (e.g. best.ckpt): keep it
            self.checkpoint_written()
            return
        shutil.rmtree(self.path, ignore_errors=True)
        self.aside.replace(self.path)
        self.aside = None

    def log(self, row: dict[str, Any]) -> None:
        if self.is_main:
            with self.metrics_file.open("a") as fh:
                fh.write(json.dumps(row) + "\n")

    def write_csv(self) -> None:
        """Mirror ``metrics.jsonl`` as ``metrics.csv`` (union of columns)."""
        if not self.is_main or not self.metrics_file.exists():
            return
        rows = [json.loads(line) for line in self.metrics_file.read_text().splitlines() if line]
        keys: list[str] = []
        for r in rows:
            keys += [k for k in r if k not in keys]
        with (self.path / "metrics.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)


@contextlib.contextmanager
def replacing(run_dir: RunDir) -> Iterator[RunDir]:
    """Run a stage in ``run_dir``; if it fails before its first checkpoint, the run that
    ``--run.overwrite`` replaced is put back (:meth:`RunDir.abandon`)."""
    try:
        yield run_dir
    except BaseException:
        run_dir.abandon()
        raise


def warmup_cosine(
    total_steps: int, warmup_steps: int, schedule: str = "cosine"
) -> Callable[[int], float]:
    """LR multiplier: linear warm-up to 1, then cosine decay to 0 (or constant)."""

    def fn(step: int) -> float:
        if warmup_steps and step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "constant":
            return 1.0
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return fn


def build_optimizer(
    params: list[torch.nn.Parameter],
    name: str,
    lr: float,
    weight_decay: float,
    momentum: float = 0.9,
) -> torch.optim.Optimizer:
    """AdamW (fused where the device supports it), Adam or SGD; no decay on 1-D params."""
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    if name == "adamw":
        return torch.optim.AdamW(groups, lr=lr, fused=True)
    if name == "adam":
        return torch.optim.Adam(groups, lr=lr, fused=True)
    if name == "sgd":
        return torch.optim.SGD(groups, lr=lr, momentum=momentum)
    raise UserError(f"optimizer must be one of ['adam', 'adamw', 'sgd'], got {name!r}")


def setup_training(
    fabric: Fabric,
    model: torch.nn.Module,
    params: list[torch.nn.Parameter],
    run: RunConfig,
    name: str,
    lr: float,
    weight_decay: float,
    momentum: float = 0.9,
) -> tuple[Any, torch.optim.Optimizer]:
    """Every stage's start: the optimizer over ``params`` (:func:`build_optimizer`), the speed
    options, then Fabric's setup of both. Returns the wrapped ``(model, optimizer)``."""
    optimizer = build_optimizer(params, name, lr, weight_decay, momentum)
    speed_options(model, run, fabric)
    return fabric.setup(model, optimizer)


def training_loader(
    fabric: Fabric, dataset: Any, batch_size: int, seed: int, num_workers: int = 0
) -> BatchLoader:
    """Shuffled, full batches, this rank's share of every epoch (both stages train from this)."""
    return BatchLoader(
        dataset,
        batch_size,
        shuffle=True,
        drop_last=True,
        seed=seed,
        rank=fabric.global_rank,
        world_size=fabric.world_size,
        num_workers=num_workers,
    )


# A run whose epoch loss ends far above where it started has diverged (e.g. --train.lr 1e8): it
# is stopped with a message instead of training on to chance in silence.
DIVERGENCE_REFERENCE_STEPS = 10
DIVERGENCE_FACTOR = 3.0


def check_divergence(
    summary: dict[str, Any], start: float | None, global_step: int, stage: str
) -> None:
    """Stop when the epoch's mean loss is both 3x and 1.0 above the mean of the run's first steps."""
    if start is None or global_step < DIVERGENCE_REFERENCE_STEPS:
        return
    loss = float(summary["train_loss"])
    if loss > DIVERGENCE_FACTOR * start and loss > start + 1.0:
        raise UserError(
            f"{stage}: the loss diverged (epoch {summary['epoch'] + 1} mean {loss:.3g}, against "
            f"{start:.3g} over the first {DIVERGENCE_REFERENCE_STEPS} steps): lower the "
            "learning rate"
        )


def patience_stop(
    epoch: int, best_epoch: int, best_score: float, patience: int | None, min_epochs: int = 0
) -> str | None:
    """Why a run stops after ``epoch`` (0-based), or ``None``: opt-in early stopping.

    With ``patience`` unset every epoch of the schedule runs. Otherwise the run stops once
    ``patience`` epochs have passed without a better val score, counted from the later of the best
    epoch and the end of epoch ``min_epochs`` (so a run never stops before ``min_epochs`` epochs,
    and the patience starts there, not at epoch 0).
    """
    if patience is None or epoch + 1 < min_epochs:
        return None
    since = max(best_epoch, min_epochs - 1)
    if epoch - since < patience:
        return None
    return (
        f"val accuracy has not improved for {epoch - best_epoch} epochs (best {best_score:.3f} at "
        f"epoch {best_epoch + 1}; train.patience {patience}, train.min_epochs {min_epochs})"
    )


StepFn = Callable[[dict[str, Any]], tuple[torch.Tensor, dict[str, float]]]


def _clock(seconds: float) -> str:
    m, sec = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def epoch_line(summary: dict[str, Any], epochs: int, elapsed: float, eta: float) -> str:
    """The persistent one-line record of an epoch: loss, accuracies, samples/s, time and ETA."""
    parts = [f"{summary['stage']} epoch {summary['epoch'] + 1}/{epochs}"]
    parts.append(f"loss {summary['train_loss']:.4f}")
    for k, v in summary.items():
        if k.endswith(("acc", "accuracy", "f1")):
            parts.append(f"{k} {v:.3f}")
    parts.append(f"{summary['samples_per_s']:.0f} samples/s")
    parts.append(f"elapsed {_clock(elapsed)}, eta {_clock(eta)}")
    return " | ".join(parts)


@dataclass
class Position:
    """Where a run is, as a checkpoint records it: the epoch, the step in it, the global step,
    and the epoch's running loss sums (and the divergence check's reference, ``start``)."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    sums: dict[str, float] = field(default_factory=lambda: {"loss": 0.0, "seen": 0})


def fit(
    fabric: Fabric,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    loader: BatchLoader,
    step_fn: StepFn,
    epochs: int,
    run_dir: RunDir,
    *,
    stage: str,
    warmup_epochs: float = 0.0,
    schedule: str = "cosine",
    grad_clip: float | None = None,
    log_every: int = 20,
    ckpt_every: int = 0,
    progress: bool = True,
    resume: str | None = None,
    extra_state: Callable[[], dict[str, Any]] | None = None,
    on_epoch_end: Callable[[int], dict[str, float]] | None = None,
    stop_early: Callable[[int], str | None] | None = None,
    after_backward: Callable[[], dict[str, float]] | None = None,
) -> dict[str, Any]:
    """Train ``model`` for ``epochs``; returns the last epoch's summary.

    ``step_fn(batch) -> (loss, metrics)`` holds everything stage specific. ``on_epoch_end(epoch)``
    may evaluate and return metrics (``val_*``) that are logged with the epoch row. Checkpoints
    ``last.ckpt`` (each epoch, and every ``ckpt_every`` steps) hold model, optimizer, schedule,
    ``(epoch, step_in_epoch)`` and RNG states; ``resume`` is ``"last"`` or a checkpoint path.
    ``stop_early(epoch)`` (after ``on_epoch_end``) returns a reason to stop after that epoch, or
    ``None``; a stopped run's checkpoint says so, so a resume of it trains no further. The summary
    has ``epochs_run``. ``after_backward()`` returns metrics read from the gradients (before
    clipping), logged and averaged like the step's own (e.g. each encoder's gradient norm).
    """
    steps_per_epoch = len(loader)
    total = steps_per_epoch * epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(total, int(warmup_epochs * steps_per_epoch), schedule)
    )
    if fabric.is_global_zero:  # temp files of a write that was killed (kill -9) are orphans
        for orphan in run_dir.path.glob(".*.tmp*"):
            orphan.unlink(missing_ok=True)
    pos = Position()
    if resume:
        pos = resume_from(fabric, model, optimizer, scheduler, run_dir, resume, epochs)

    def save(name: str, stopped: bool = False) -> None:
        if fabric.is_global_zero:
            state = {
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": pos.epoch,
                "step_in_epoch": pos.step_in_epoch,
                "global_step": pos.global_step,
                "stage": stage,
                "rng": rng_state(),
                "epoch_sums": dict(pos.sums),
                "stopped": stopped,
                "world_size": fabric.world_size,
                **(extra_state() if extra_state else {}),
            }
            atomic_save(state, run_dir.path / name)
            run_dir.checkpoint_written()
        fabric.barrier()

    summary: dict[str, Any] = {}
    # One bar over the whole run (overall ETA) on a terminal, and on every output one persistent
    # line per epoch, so the history stays on screen and in logs (also with progress off).
    rank0 = fabric.is_global_zero
    bar = tqdm(
        total=total,
        initial=pos.global_step,
        desc=stage,
        disable=not (progress and rank0 and sys.stderr.isatty()),
        unit="batch",
        leave=False,
        mininterval=0.5,
        dynamic_ncols=True,
    )
    run_t0, run_step0, start_epoch = time.perf_counter(), pos.global_step, pos.epoch
    for epoch in range(start_epoch, epochs):
        model.train()
        loader.set_epoch(epoch, pos.step_in_epoch if epoch == start_epoch else 0)
        if epoch != start_epoch or not pos.step_in_epoch:
            pos.sums.update(loss=0.0, seen=0)
        pos.epoch, pos.step_in_epoch, t0 = epoch, loader.start_step, time.perf_counter()

        def checkpoint() -> None:  # within the epoch, every ckpt_every steps
            save("last.ckpt")

        seen, metric_sums, step_lr = train_one_epoch(
            fabric, model, optimizer, scheduler, loader, step_fn, pos, run_dir, bar,
            stage=stage, epochs=epochs, grad_clip=grad_clip, log_every=log_every,
            ckpt_every=ckpt_every, after_backward=after_backward, checkpoint=checkpoint,
        )  # fmt: skip
        summary = epoch_summary(fabric, stage, pos, seen, metric_sums, step_lr, scheduler, t0)
        check_divergence(summary, pos.sums.get("start"), pos.global_step, stage)
        check_weights(model, stage, epoch)
        if on_epoch_end is not None:
            summary.update(on_epoch_end(epoch))
        reason = stop_early(epoch) if stop_early is not None else None
        summary["epochs_run"] = epoch + 1
        run_dir.log(summary)
        pos.epoch, pos.step_in_epoch = epoch + 1, 0
        save("last.ckpt", stopped=reason is not None)
        if rank0:
            elapsed = time.perf_counter() - run_t0
            done = max(pos.global_step - run_step0, 1)
            line = epoch_line(summary, epochs, elapsed, elapsed / done * (total - pos.global_step))
            tqdm.write(line, file=sys.stdout)  # above any open bar (a study's, a table's)
            if reason:
                tqdm.write(f"{stage}: stopped after epoch {epoch + 1}: {reason}", file=sys.stdout)
        if reason:
            break
    bar.close()
    run_dir.write_csv()
    if rank0 and run_dir.metrics_file.exists():
        from convitac.viz.run_plots import plot_curves

        plot_curves(run_dir.metrics_file, run_dir.path / "curves.png")
    return summary


def resume_from(
    fabric: Fabric,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    run_dir: RunDir,
    resume: str,
    epochs: int,
) -> Position:
    """Load model, optimizer, schedule and RNG states from ``resume`` (``"last"`` or a path) and
    return where the run stands; the metrics rows logged after that checkpoint are dropped (the
    resumed run replays them). A run that stopped early resumes at its end."""
    path = run_dir.path / "last.ckpt" if resume == "last" else Path(resume)
    ckpt = load_checkpoint(path)
    saved_world = int(ckpt.get("world_size", 1))
    left = ckpt["epoch"] < epochs and not ckpt.get("stopped")  # training left to do
    if saved_world != fabric.world_size and left:
        raise UserError(
            f"{path} was written by a run of {saved_world} process(es), this one has "
            f"{fabric.world_size}: the steps per epoch, the learning-rate schedule and each "
            "rank's data order follow the world size, so a resume under another one is "
            f"refused; resume with {saved_world} process(es) (--run.devices, --run.num_nodes), "
            "or start a new run"
        )
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    pos = Position(ckpt["epoch"], ckpt["step_in_epoch"], ckpt["global_step"])
    set_rng_state(ckpt["rng"])
    if ckpt.get("stopped"):  # it stopped early: nothing left to train
        pos.epoch, pos.step_in_epoch = epochs, 0
    if pos.step_in_epoch and "epoch_sums" in ckpt:
        pos.sums.update(ckpt["epoch_sums"])
    if "start" in ckpt.get("epoch_sums", {}):  # the divergence check's reference
        pos.sums["start"] = ckpt["epoch_sums"]["start"]
    if fabric.is_global_zero and run_dir.metrics_file.exists():
        lines = run_dir.metrics_file.read_text().splitlines()
        kept = [x for x in lines if x and json.loads(x).get("step", 0) <= pos.global_step]
        run_dir.metrics_file.write_text("".join(x + "\n" for x in kept))
    fabric.print(f"resumed {path} at epoch {pos.epoch}, step {pos.step_in_epoch}")
    return pos


def train_one_epoch(
    fabric: Fabric,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    loader: BatchLoader,
    step_fn: StepFn,
    pos: Position,
    run_dir: RunDir,
    bar: Any,
    *,
    stage: str,
    epochs: int,
    grad_clip: float | None,
    log_every: int,
    ckpt_every: int,
    after_backward: Callable[[], dict[str, float]] | None,
    checkpoint: Callable[[], None],
) -> tuple[int, dict[str, float], float]:
    """One pass over this rank's share of the data: step, backward, clip, optimizer and schedule
    step, the loss checked and summed into ``pos``, a row logged every ``log_every`` steps.
    Returns ``(samples seen here, sample-weighted metric sums, the last step's rate)``."""
    seen, t0 = 0, time.perf_counter()  # this process's samples, for the rate
    metric_sums: dict[str, float] = {}
    step_lr = scheduler.get_last_lr()[0]
    for batch in loader:
        loss, metrics = step_fn(batch)
        optimizer.zero_grad(set_to_none=True)
        fabric.backward(loss)
        if after_backward is not None:
            metrics = {**metrics, **after_backward()}
        if grad_clip:
            fabric.clip_gradients(model, optimizer, max_norm=grad_clip, error_if_nonfinite=False)
        step_lr = scheduler.get_last_lr()[0]  # the rate this step used
        optimizer.step()
        scheduler.step()
        pos.global_step += 1
        pos.step_in_epoch += 1
        n = batch["vision"].shape[0]
        seen += n
        # the loss of the global batch (every rank's mean of equal-size batches)
        reduced: Any = (
            fabric.all_reduce(loss.detach(), reduce_op="mean")
            if fabric.world_size > 1
            else loss.detach()
        )
        loss_value = float(reduced)
        if not math.isfinite(loss_value):
            raise UserError(
                f"{stage}: the loss diverged to {loss_value} at epoch {pos.epoch + 1}, step "
                f"{pos.step_in_epoch}: lower the learning rate"
            )
        if pos.global_step <= DIVERGENCE_REFERENCE_STEPS:  # the loss at the start of the run
            pos.sums["start"] = pos.sums.get("start", 0.0) + loss_value / DIVERGENCE_REFERENCE_STEPS
        pos.sums["loss"] += loss_value * n
        pos.sums["seen"] += n
        for k, v in metrics.items():
            metric_sums[k] = metric_sums.get(k, 0.0) + float(v) * n
        rate = seen * fabric.world_size / (time.perf_counter() - t0)
        bar.set_postfix(
            epoch=f"{pos.epoch + 1}/{epochs}",
            loss=f"{loss_value:.3f}",
            samples_s=f"{rate:.0f}",
            refresh=False,
        )
        bar.update(1)
        if pos.global_step % log_every == 0:
            run_dir.log(
                {
                    "stage": stage,
                    "epoch": pos.epoch,
                    "step": pos.global_step,
                    "loss": loss_value,
                    "lr": scheduler.get_last_lr()[0],
                    "samples_per_s": rate,
                    **metrics,
                }
            )
        if ckpt_every and pos.global_step % ckpt_every == 0:
            checkpoint()
    return seen, metric_sums, step_lr


def epoch_summary(
    fabric: Fabric,
    stage: str,
    pos: Position,
    seen: int,
    metric_sums: dict[str, float],
    step_lr: float,
    scheduler: Any,
    t0: float,
) -> dict[str, Any]:
    """The epoch's row: mean loss and metrics over every rank's samples, the last step's rate
    (the schedule spans the run when the last epoch's is near 0) and this epoch's throughput."""
    local_seen = seen
    if fabric.world_size > 1:  # the epoch's metrics over every rank's samples
        keys = sorted(metric_sums)
        t = torch.tensor([seen, *[metric_sums[k] for k in keys]], dtype=torch.float64)
        t = cast(torch.Tensor, fabric.all_reduce(t.to(fabric.device), reduce_op="sum")).cpu()
        seen = int(t[0])
        metric_sums = {k: float(t[i + 1]) for i, k in enumerate(keys)}
    return {
        "stage": stage,
        "epoch": pos.epoch,
        "step": pos.global_step,
        "train_loss": pos.sums["loss"] / max(pos.sums["seen"], 1),
        **{k: v / max(seen, 1) for k, v in metric_sums.items()},
        "lr": step_lr if seen else scheduler.get_last_lr()[0],
        "samples_per_s": local_seen * fabric.world_size / max(time.perf_counter() - t0, 1e-9),
    }


def check_weights(model: torch.nn.Module, stage: str, epoch: int) -> None:
    """A finite loss can hide weights that already overflowed (e.g. a huge learning rate): the
    run stops, naming the first non-finite trainable parameter, before any checkpoint of it."""
    bad = next(
        (
            n
            for n, p in model.named_parameters()
            if p.requires_grad and not bool(torch.isfinite(p).all())
        ),
        None,
    )
    if bad is not None:
        raise UserError(
            f"{stage}: parameter {bad} is not finite after epoch {epoch + 1} (the run "
            "diverged): lower the learning rate; no checkpoint of this epoch was written"
        )
