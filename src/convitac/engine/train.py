"""Stage 2: train a classifier (ConViTac, with or without CEC) on one task, then evaluate it.

The frozen contrastive encoder from Stage 1 is loaded from ``contrastive`` (a file or a pretrain
run directory). When stage-2 inputs are not augmented its tokens never change, so they are
computed once per split and reused every epoch (``train.cache_contrastive``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from convitac.config import Config, validate
from convitac.data import create_dataset
from convitac.data.preprocess import from_config, is_default
from convitac.data.tasks import (
    class_names,
    declared_names,
    labelled_subset,
    select_task,
    warn_missing_classes,
)
from convitac.data.transforms import light_augment
from convitac.engine.checkpoint import (
    atomic_save,
    export_model,
    load_checkpoint,
    load_encoder,
    write_model_card,
)
from convitac.engine.evaluate import (
    cache_tokens,
    collapse_warning,
    eval_report,
    evaluate,
    format_confusion,
    write_eval,
)
from convitac.engine.loop import (
    CEC_INFERENCE_KEYS,
    RunDir,
    autocast_dtype,
    fit,
    patience_stop,
    record_inputs,
    replacing,
    setup_fabric,
    setup_training,
    training_loader,
)
from convitac.engine.modality import (
    attention_mass,
    encoder_pair,
    grad_norms,
    modality_drop_codes,
    modulate,
    ogm_coefficients,
    reliance_line,
    score_splits,
)
from convitac.errors import UserError
from convitac.models import create_contrastive_encoder, create_model, param_mib

CONVITAC_KEYS = (
    "fusion",
    "conditioning",
    "conditioning_source",
    "cec_tokens",
    "cec_residual",
    "cec_shared_proj",
    "cec_frames",
    "cec_image_size",
    "cec_pool_residual",
    "cec_attend",
    "token_grid",
    "embed_dim",
    "depth",
)
WEIGHT_KEYS = ("vision_weights", "touch_weights")
TRAINING_ONLY = ("mask_tokens", "aux_heads")
PREPROCESS_KEYS = (
    "background",
    "normalize",
)  # what Stage 1 and Stage 2 must share  # model kwargs / state of training-only parts
REMEDY_KEYS = ("modality_dropout", "aux_heads", "ogm_alpha")  # train.* remedies, ConViTac only
TOUCH_KEYS = ("freeze_touch", "touch_offset")  # the touch encoder's options, for every family


def model_kwargs(cfg: Config, num_classes: int, sample: dict[str, Any]) -> dict[str, Any]:
    """The registered model's keyword arguments: data shape, then non-null ``model.*`` keys.

    ConViTac's ablation axes do not exist in the baselines: for a baseline, a ``model.*`` key that
    differs from its default is an error rather than silently ignored. ``model.kwargs`` goes to
    the factory last.
    """
    from convitac.config import ModelConfig
    from convitac.models.baselines import base_name

    kw: dict[str, Any] = dict(
        num_classes=num_classes,
        img_size=int(sample["vision"].shape[-1]),
        vision_frames=int(sample["vision"].shape[0]),
        touch_frames=int(sample["touch"].shape[0]),
    )
    m, defaults = cfg.model, ModelConfig()
    baseline = base_name(m.name)
    for key in WEIGHT_KEYS:  # every model family takes local weight files for its encoders
        if getattr(m, key) is not None:
            kw[key] = getattr(m, key)
    if m.touch_weights is not None and not baseline:
        from convitac.models.tactile import describe, detect_layout, read_layout_file

        state = read_layout_file(m.touch_weights)
        layout = detect_layout(state) if m.touch_format == "auto" else m.touch_format
        if layout != "timm":  # a foundation encoder's architecture travels with the model
            kw["touch_layout"] = describe(layout, state)
    elif m.touch_format not in ("auto", "timm"):
        raise UserError(f"--model.touch_format {m.touch_format} needs --model.touch_weights FILE")
    if not baseline:
        kw.update(freeze_touch=m.freeze_touch, touch_offset=m.touch_offset)
        # the training-only parts of the modality-use remedies (absent from the export)
        if cfg.train.modality_dropout > 0:
            kw["mask_tokens"] = True
        if cfg.train.aux_heads > 0:
            kw["aux_heads"] = True
    else:
        used = [k for k in REMEDY_KEYS if getattr(cfg.train, k)]
        if used:
            raise UserError(
                f"train.{used[0]} is a ConViTac option (its encoders' tokens and heads); baseline "
                f"{m.name!r} has no such route"
            )
    for key in (*CONVITAC_KEYS, "drop_rate"):
        value = getattr(m, key)
        if baseline and key in CONVITAC_KEYS:
            if key in CEC_INFERENCE_KEYS:
                continue  # not the baseline's: record_inputs records them as null, with a note
            if value != getattr(defaults, key):
                raise UserError(
                    f"model.{key} is a ConViTac option; baseline {m.name!r} has no such axis "
                    f"(pass its own arguments with --model.kwargs)"
                )
            continue
        if value is not None:
            kw[key] = value
    if m.kwargs and not baseline:  # a baseline's factory checks its own (check_arguments)
        import inspect

        from convitac.models.convitac import create_convitac

        known = set(inspect.signature(create_convitac).parameters)
        unknown = sorted(set(m.kwargs) - known)
        if unknown:
            raise UserError(
                f"--model.kwargs: {m.name} takes no argument {', '.join(map(repr, unknown))}; "
                f"its arguments: {', '.join(sorted(known - {'contrastive_encoder'}))}"
            )
    kw.update(m.kwargs)
    return kw


def input_spec(kwargs: dict[str, Any], pre: Any = None) -> dict[str, Any]:
    """What a model's inputs must be, recorded in its export (``convitac predict`` reads it); with
    a sensor preprocessing (:class:`~convitac.data.preprocess.Preprocess`), its description."""
    from convitac.data.transforms import MEAN, STD

    extra = {"preprocess": pre.describe()} if pre is not None else {}
    mean: Any = list(MEAN)
    std: Any = list(STD)
    if pre is not None:  # the statistics the model applies, per modality (not ImageNet's)
        stats = pre.describe()["stats"]
        mean = {m: list(stats[m][0]) for m in ("vision", "touch")}
        std = {m: list(stats[m][1]) for m in ("vision", "touch")}
    return {
        **extra,
        "image_size": int(kwargs["img_size"]),
        "vision_frames": int(kwargs["vision_frames"]),
        "touch_frames": int(kwargs["touch_frames"]),
        "channels": "RGB",
        "dtype": "uint8 frames, scaled to [0, 1] then normalised",
        "mean": mean,
        "std": std,
        "resize": "bilinear, to image_size x image_size (PIL)",
    }


def spec_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Model kwargs without local weight files and training-only parts: an export must rebuild
    without them."""
    return {k: v for k, v in kwargs.items() if k not in WEIGHT_KEYS + TRAINING_ONLY}


def inference_state(model: Any) -> dict[str, Any]:
    """The state dict of what inference uses (training-only parts left out), on the CPU."""
    return {k: v.cpu() for k, v in model.state_dict().items() if not k.startswith(TRAINING_ONLY)}


def write_weights_report(model: Any, run_dir: Path) -> None:
    """Record where every backbone's initial weights came from (file + SHA-256, or random)."""
    report = model.weights_report() if hasattr(model, "weights_report") else {}
    if report:
        (run_dir / "weights.json").write_text(json.dumps(report, indent=2))


def contrastive_encoder_for(cfg: Config, contrastive: str | Path | None, img_size: int) -> Any:
    """The frozen encoder CEC's queries come from, per ``model.conditioning_source``.

    ``stage1`` loads the Stage-1 file; ``random_frozen`` builds the ``contrastive.encoder``
    architecture with random weights (seeded from ``run.seed``); ``learned`` needs none. Built
    under a forked RNG, so the model's own initialisation does not depend on the source.
    """
    source = cfg.model.conditioning_source
    if cfg.model.conditioning == "none" or source == "learned":
        return None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.run.seed + 1_000_003)
        if source == "random_frozen":
            grid = {"token_grid": cfg.model.token_grid} if cfg.model.token_grid else {}
            from convitac.models.contrastive import tower_kwargs

            return create_contrastive_encoder(
                cfg.contrastive.encoder,
                img_size=img_size,
                **grid,
                **tower_kwargs(cfg.contrastive.towers),
            )
        if contrastive is None:
            raise UserError(
                f"conditioning {cfg.model.conditioning!r} needs a Stage-1 contrastive encoder: pass "
                "--contrastive-encoder PATH (written by `convitac pretrain`), train without CEC "
                "with --model.conditioning none, or run a control with "
                "--model.conditioning_source random_frozen|learned"
            )
        encoder = load_encoder(contrastive)
        record_stage1(cfg, Path(contrastive))
    if encoder.config["img_size"] != img_size:
        raise UserError(
            f"contrastive encoder {contrastive} was trained on {encoder.config['img_size']}px frames, "
            f"but data.image_size gives {img_size}px"
        )
    return encoder


def record_stage1(cfg: Config, contrastive: Path, say: Any = print) -> None:
    """Make ``cfg.contrastive`` what the Stage-1 run that wrote ``contrastive`` used (its
    ``config.yaml``), with a note when the options given said otherwise: the run records the
    encoder it was conditioned on, not the one its options named."""
    from convitac.config import config_from_dict
    from convitac.engine.saved import run_config

    saved_data = run_config(contrastive).get("data") or {}
    for key in PREPROCESS_KEYS:  # E^c sees the frames as Stage 1 preprocessed them, or not at all
        if key in saved_data and str(saved_data[key]) != str(getattr(cfg.data, key)):
            raise UserError(
                f"contrastive encoder {contrastive} was pretrained with data.{key} "
                f"{saved_data[key]!r}, this run has {getattr(cfg.data, key)!r}: its queries would "
                f"come from frames it never saw; pass --data.{key} {saved_data[key]} or pretrain "
                "an encoder with this preprocessing"
            )
    saved = run_config(contrastive).get("contrastive")
    if not saved:
        return
    ran = config_from_dict({"contrastive": saved}).contrastive
    differ = [k for k in vars(ran) if getattr(ran, k) != getattr(cfg.contrastive, k)]
    if differ:
        say(
            f"note: the contrastive encoder {contrastive} was pretrained with "
            + ", ".join(f"contrastive.{k} {getattr(ran, k)!r}" for k in differ)
            + "; recorded as such (the contrastive.* options given do not apply to it)"
        )
        cfg.contrastive = ran


# ---- Stage 2, top to bottom: train() and the steps it calls, in the order it calls them --------
@dataclass
class TaskData:
    """The splits of one task, and what the run reports about them."""

    splits: dict[str, Any]
    task: str
    num_classes: int
    names: list[str]

    @property
    def train(self) -> Any:
        return self.splits["train"]


def train(
    cfg: Config,
    contrastive: str | Path | None = None,
    splits: dict[str, Any] | None = None,
    *,
    on_val: Any = None,
    score_test: bool = True,
) -> dict[str, Any]:
    """Run Stage 2 and evaluate on the test split.

    Returns ``{"run_dir", "test": metrics, "val": metrics or None, "params_mib", "spec"}``.
    ``on_val(epoch, val_accuracy)`` is called after each epoch's validation (``convitac tune``'s
    pruner; it may raise to stop the run). ``score_test=False`` never reads the test split (tuning
    selects on val only): no test metrics, no ``eval.json``.
    """
    validate(cfg)
    if cfg.train.epochs < 1:
        raise UserError(
            f"train.epochs must be >= 1, got {cfg.train.epochs} (0 would evaluate and export an "
            "untrained model)"
        )
    fabric = setup_fabric(cfg.run)
    data = build_splits(cfg, splits, score_test, fabric.print)
    model, encoder, kwargs, pre = build_classifier(cfg, data, contrastive, fabric.print)
    # Everything is validated (config, data, model, encoder): only now is the run directory touched.
    run_dir = RunDir(cfg, "train", fabric)
    with replacing(run_dir):
        if fabric.is_global_zero:
            write_weights_report(model, run_dir.path)
        spec = model_spec(cfg, data, kwargs, encoder, pre, fabric)
        sizes = {
            "params_mib": param_mib(model.parameters()),
            "trainable_mib": param_mib(p for p in model.parameters() if p.requires_grad),
        }
        t = cfg.train
        trainable = [p for p in model.parameters() if p.requires_grad]
        model, optimizer = setup_training(
            fabric, model, trainable, cfg.run, t.optimizer, t.lr, t.weight_decay, t.momentum
        )
        amp = autocast_dtype(fabric)
        caches = contrastive_caches(cfg, model, data, fabric.device, amp)
        loader = training_loader(
            fabric, data.train, t.batch_size, cfg.run.seed, cfg.data.num_workers
        )
        step = ClassifierStep(cfg, fabric, model, pre, data, caches, loader)
        select = ValSelection(cfg, fabric, model, data, caches, spec, run_dir.path, amp, on_val)
        summary = fit(
            fabric,
            model,
            optimizer,
            loader,
            step,
            t.epochs,
            run_dir,
            stage="train",
            warmup_epochs=t.warmup_epochs,
            schedule=t.schedule,
            grad_clip=t.grad_clip,
            log_every=cfg.run.log_every,
            ckpt_every=cfg.run.ckpt_every,
            progress=cfg.run.progress,
            resume=cfg.run.resume,
            extra_state=lambda: {"spec": spec},
            on_epoch_end=select.on_epoch_end,
            stop_early=select.stop_early,
            after_backward=step.after_backward if step.pair is not None else None,
        )
        if "val" not in data.splits and fabric.is_global_zero:  # best is the last epoch
            save_best(model, spec, t.epochs - 1, None, select.path)
        fabric.barrier()
        result: dict[str, Any] = {
            "run_dir": run_dir.path,
            "spec": spec,
            **sizes,
            "val": None,
            "test": None,
            "epochs_run": int(summary.get("epochs_run", t.epochs)),
            "train_samples": len(data.train),  # the labelled training samples Stage 2 saw
        }
        if fabric.is_global_zero:
            result.update(finish(cfg, model, spec, data, run_dir.path, fabric, amp))
        return result


def build_splits(
    cfg: Config, splits: dict[str, Any] | None, score_test: bool, say: Any = print
) -> TaskData:
    """The task's splits (built from ``cfg`` unless given), labelled share applied, test dropped
    when it must not be read, with a warning for each thing a user should know about them."""
    task = cfg.data.task
    declared = declared_names(cfg)  # once: it reads a folder's manifest or builds the world
    splits, num_classes = select_task(
        splits if splits is not None else create_dataset(cfg),
        task,
        cfg.data.dataset,
        len(declared.get(task, [])),
        say,
    )
    if cfg.train.label_fraction < 1.0:  # Stage 2 sees the labels of a share of the objects
        splits = {**splits, "train": labelled_subset(
            splits["train"], task, cfg.train.label_fraction, cfg.run.seed
        )}  # fmt: skip
        say(
            f"train.label_fraction {cfg.train.label_fraction}: {len(splits['train'])} labelled "
            f"training samples of {len(set(splits['train'].object_ids))} objects"
        )
    record_inputs(cfg, splits["train"][0], say)
    if not score_test:
        splits = {k: v for k, v in splits.items() if k != "test"}
    elif "test" not in splits:
        say(
            f"warning: dataset {cfg.data.dataset!r} has no test split: this run is selected on "
            "val and never tested (eval.json will not be written)"
        )
    names = class_names(declared, task, num_classes)
    warn_missing_classes(splits, task, names, say)
    return TaskData(splits, task, num_classes, names)


def build_classifier(
    cfg: Config, data: TaskData, contrastive: str | Path | None, say: Any = print
) -> tuple[Any, Any, dict[str, Any], Any]:
    """The model to train, its frozen contrastive encoder (or ``None``), its keyword arguments
    and the sensor preprocessing that travels with it: ``(model, encoder, kwargs, pre)``."""
    from convitac.models.baselines import SSL_BASELINES, base_name

    kwargs = model_kwargs(cfg, data.num_classes, data.train[0])
    if "val" not in data.splits:
        say(
            "warning: no validation split (data.val_fraction 0?): best.ckpt is the last epoch, "
            "and nothing was selected on held-out data"
        )
    baseline = base_name(cfg.model.name)
    if baseline in SSL_BASELINES:
        raise UserError(
            f"{cfg.model.name} is self-supervised: pretrain it with `convitac pretrain "
            f"--model.name {cfg.model.name}`, then fit its linear probe with `convitac probe RUN`"
        )
    encoder = None if baseline else contrastive_encoder_for(cfg, contrastive, kwargs["img_size"])
    extra = {} if baseline else {"contrastive_encoder": encoder}
    model: Any = create_model(cfg.model.name, **kwargs, **extra)
    pre = from_config(cfg.data, data.train)  # the sensor preprocessing; it travels with the model
    if not is_default(cfg.data):
        model.preprocess = pre
    return model, encoder, kwargs, pre


def model_spec(
    cfg: Config, data: TaskData, kwargs: dict[str, Any], encoder: Any, pre: Any, fabric: Any
) -> dict[str, Any]:
    """What an export records to rebuild and feed the model (``convitac predict`` reads it)."""
    return {
        "name": cfg.model.name,
        "kwargs": spec_kwargs(kwargs),
        "contrastive": encoder.config if encoder is not None else None,
        "task": data.task,
        "num_classes": data.num_classes,
        "class_names": data.names,
        "input": input_spec(kwargs, None if is_default(cfg.data) else pre),
        "precision": str(getattr(fabric._precision, "precision", "32-true")),
    }


def contrastive_caches(
    cfg: Config, model: Any, data: TaskData, device: Any, amp: Any
) -> dict[str, torch.Tensor]:
    """Frozen E^c tokens, computed once per split when inputs are not augmented; the same function
    (and so the same precision) serves training, validation, the final test and `convitac eval`."""
    t = cfg.train
    if model.cec is None or not model.cec.cacheable or not t.cache_contrastive or t.augment:
        return {}
    # on the module itself: a frozen encoder's forward, nothing for DDP to sync
    return {
        name: cache_tokens(model.module, data.splits[name], device, amp)
        for name in ("train", "val")
        if name in data.splits
    }


class ClassifierStep:
    """One optimisation step of Stage 2 (``fit`` calls it per batch): cross-entropy on the
    model's logits, and with a modality-use remedy on (``train.modality_dropout``,
    ``train.aux_heads``) the model's training forward, the unimodal heads' losses and, after the
    backward pass, OGM-GE's modulation of the dominant encoder's gradient."""

    def __init__(
        self,
        cfg: Config,
        fabric: Any,
        model: Any,
        pre: Any,
        data: TaskData,
        caches: dict[str, torch.Tensor],
        loader: Any,
    ) -> None:
        self.t, self.seed, self.fabric, self.model, self.pre = (
            cfg.train,
            cfg.run.seed,
            fabric,
            model,
            pre,
        )
        self.task, self.size, self.caches, self.loader = data.task, len(data.train), caches, loader
        self.remedies = self.t.modality_dropout > 0 or self.t.aux_heads > 0
        if self.remedies:
            model.mark_forward_method("forward_train")  # under DDP too
        self.drop_codes: dict[int, np.ndarray] = {}  # epoch -> per-sample codes (modality dropout)
        self.last_aux: dict[str, Any] = {}  # the step's unimodal logits and labels, for OGM-GE
        self.pair = encoder_pair(model)  # the gradient that reaches each modality, per step

    def __call__(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        t, fabric, pre, model = self.t, self.fabric, self.pre, self.model
        v = pre.unit(fabric.to_device(batch["vision"]), "vision")
        tt = pre.unit(fabric.to_device(batch["touch"]), "touch")
        if t.augment:
            v, tt = light_augment(v, t.augment_strength), light_augment(tt, t.augment_strength)
        cache = self.caches.get("train")
        tokens = cache[batch["index"]].to(fabric.device) if cache is not None else None
        y = fabric.to_device(batch["labels"][self.task])
        if not self.remedies:
            logits = model(pre.norm(v, "vision"), pre.norm(tt, "touch"), tokens)
            loss = F.cross_entropy(logits.float(), y, label_smoothing=t.label_smoothing)
            return loss, {"train_acc": float((logits.argmax(1) == y).float().mean())}
        drop = None
        extra: dict[str, float] = {}
        if t.modality_dropout > 0:
            drop = fabric.to_device(torch.as_tensor(self.drop_codes_for(batch["index"])))
            extra["dropped"] = float((drop > 0).float().mean())
        logits, aux = model.forward_train(
            pre.norm(v, "vision"), pre.norm(tt, "touch"), tokens, drop
        )
        loss = F.cross_entropy(logits.float(), y, label_smoothing=t.label_smoothing)
        for m, out in aux.items():
            aux_loss = F.cross_entropy(out.float(), y)
            loss = loss + t.aux_heads * aux_loss
            extra[f"aux_loss_{m}"] = float(aux_loss.detach())
        self.last_aux.update(aux=aux, y=y)
        return loss, {"train_acc": float((logits.argmax(1) == y).float().mean()), **extra}

    def drop_codes_for(self, index: torch.Tensor) -> np.ndarray:
        """This epoch's modality-dropout codes of the batch's samples (drawn once per epoch)."""
        epoch = self.loader.epoch
        if epoch not in self.drop_codes:
            self.drop_codes.clear()
            self.drop_codes[epoch] = modality_drop_codes(
                self.size, self.t.modality_dropout, self.seed, epoch
            )
        return self.drop_codes[epoch][index.numpy()]

    def after_backward(self) -> dict[str, float]:
        assert self.pair is not None
        out = grad_norms(self.pair)  # what reached each encoder, before any modulation
        if self.t.ogm_alpha > 0 and self.last_aux.get("aux"):
            coeffs = ogm_coefficients(self.last_aux["aux"], self.last_aux["y"], self.t.ogm_alpha)
            modulate(self.pair, coeffs, self.t.ogm_noise)
            out.update({f"ogm_coeff_{m}": c for m, c in coeffs.items()})
        return out


def save_best(model: Any, spec: dict[str, Any], epoch: int, val: float | None, path: Path) -> None:
    """``best.ckpt``: what inference uses of the model (no training-only parts), its spec, the
    epoch and (with a val split) the val accuracy it was selected on."""
    state = {"model": inference_state(model), "spec": spec, "epoch": epoch}
    atomic_save(state if val is None else {**state, "val_accuracy": val}, path)


class ValSelection:
    """The val pass after each epoch: its metrics and attention mass for the log, ``best.ckpt``
    kept at the best val accuracy, the tuner's callback, and the opt-in early stop."""

    def __init__(
        self,
        cfg: Config,
        fabric: Any,
        model: Any,
        data: TaskData,
        caches: dict[str, torch.Tensor],
        spec: dict[str, Any],
        run_dir: Path,
        amp: Any,
        on_val: Any = None,
    ) -> None:
        self.t, self.fabric, self.model, self.data, self.caches = (
            cfg.train,
            fabric,
            model,
            data,
            caches,
        )
        self.spec, self.amp, self.on_val = spec, amp, on_val
        self.path = run_dir / "best.ckpt"
        self.score, self.epoch = -1.0, -1
        if cfg.run.resume and self.path.is_file():  # a resumed run keeps its best score and file
            kept = load_checkpoint(self.path)
            self.score, self.epoch = float(kept.get("val_accuracy", -1.0)), int(kept["epoch"])

    def on_epoch_end(self, epoch: int) -> dict[str, float]:
        if "val" not in self.data.splits:
            return {}
        val, device, cache = self.data.splits["val"], self.fabric.device, self.caches.get("val")
        d = self.data
        m = evaluate(self.model, val, d.task, d.num_classes, device, 64, cache, self.amp)
        mass = attention_mass(self.model, val, device, self.amp, cache)
        if m["accuracy"] > self.score:  # every rank keeps the score (and so stops alike)
            self.score, self.epoch = m["accuracy"], epoch
            if self.fabric.is_global_zero:
                save_best(self.model, self.spec, epoch, m["accuracy"], self.path)
        if self.on_val is not None:
            self.on_val(epoch, m["accuracy"])
        return {"val_accuracy": m["accuracy"], "val_macro_f1": m["macro_f1"], **(mass or {})}

    def stop_early(self, epoch: int) -> str | None:
        """Opt-in early stopping on val (:func:`~convitac.engine.loop.patience_stop`)."""
        if "val" not in self.data.splits:
            return None
        return patience_stop(epoch, self.epoch, self.score, self.t.patience, self.t.min_epochs)


def finish(
    cfg: Config,
    model: Any,
    spec: dict[str, Any],
    data: TaskData,
    run_dir: Path,
    fabric: Any,
    amp: Any,
) -> dict[str, Any]:
    """After training (rank 0): ``best.ckpt`` loaded and exported, val and test scored once with
    the function ``convitac eval`` uses, modality use, ``eval.json`` and the model card."""
    raw = model.module if hasattr(model, "module") else model
    if hasattr(raw, "strip_training_parts"):  # the export has no mask tokens, aux heads
        raw.strip_training_parts()
    best_path = run_dir / "best.ckpt"
    best_ckpt = load_checkpoint(best_path)
    raw.load_state_dict(best_ckpt["model"])
    out: dict[str, Any] = {"best_epoch": int(best_ckpt["epoch"])}
    export_model(raw, spec, run_dir / "export")
    # Everything reported comes from best.ckpt, the checkpoint selected on val.
    out.update(
        score_splits(
            raw, data.splits, data.task, data.num_classes, fabric.device, amp, cfg.run.seed
        )
    )
    if out["test"] is not None:
        val = {k: v for k, v in (out["val"] or {}).items() if k != "confusion"} or None
        report = eval_report(
            data.task,
            "test",
            best_path,
            data.names,
            out["test"],
            best_epoch=out["best_epoch"],
            val=val,
            reliance=out.get("reliance"),
        )
        write_eval(run_dir, report, f"{spec['name']}, {data.task}, test (best.ckpt)")
        fabric.print(
            f"test {data.task} (best.ckpt, epoch {out['best_epoch'] + 1}): accuracy "
            f"{out['test']['accuracy']:.3f}, macro-F1 {out['test']['macro_f1']:.3f} "
            f"(chance {out['test']['chance']:.3f}, n={out['test']['n']})"
        )
        fabric.print(format_confusion(out["test"]["confusion"], data.names))
        if out.get("reliance"):
            fabric.print(reliance_line(out["reliance"]))
    for split in ("val", "test"):  # a collapsed model is never silent
        if out.get(split):
            warning = collapse_warning(out[split]["confusion"], data.names, split, cfg.train.lr)
            if warning:
                fabric.print(warning)
                break
    write_model_card(run_dir / "export", spec, out.get("val"), out.get("test"))
    return out
