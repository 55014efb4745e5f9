"""Stage 2: train a classifier (ConViTac, with or without CEC) on one task, then evaluate it.

The frozen contrastive encoder from Stage 1 is loaded from ``contrastive`` (a file or a pretrain
run directory). When stage-2 inputs are not augmented its tokens never change, so they are
computed once per split and reused every epoch (``train.cache_contrastive``).
"""

from __future__ import annotations

import json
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
    eval_report,
    evaluate,
    format_confusion,
    score,
    write_eval,
)
from convitac.engine.loop import (
    CEC_INFERENCE_KEYS,
    RunDir,
    autocast_dtype,
    build_optimizer,
    fit,
    patience_stop,
    record_inputs,
    replacing,
    setup_fabric,
    speed_options,
    training_loader,
)
from convitac.engine.modality import (
    attention_mass,
    encoder_pair,
    grad_norms,
    modality_drop_codes,
    modulate,
    ogm_coefficients,
    reliance,
    reliance_line,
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
            return create_contrastive_encoder(cfg.contrastive.encoder, img_size=img_size, **grid)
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
    task = cfg.data.task
    declared = declared_names(cfg)  # once: it reads a folder's manifest or builds the world
    splits, num_classes = select_task(
        splits if splits is not None else create_dataset(cfg),
        task,
        cfg.data.dataset,
        len(declared.get(task, [])),
        fabric.print,
    )
    if cfg.train.label_fraction < 1.0:  # Stage 2 sees the labels of a share of the objects
        splits = {**splits, "train": labelled_subset(
            splits["train"], task, cfg.train.label_fraction, cfg.run.seed
        )}  # fmt: skip
        fabric.print(
            f"train.label_fraction {cfg.train.label_fraction}: {len(splits['train'])} labelled "
            f"training samples of {len(set(splits['train'].object_ids))} objects"
        )
    train_ds = splits["train"]
    record_inputs(cfg, train_ds[0], fabric.print)
    if not score_test:
        splits = {k: v for k, v in splits.items() if k != "test"}
    elif "test" not in splits:
        fabric.print(
            f"warning: dataset {cfg.data.dataset!r} has no test split: this run is selected on "
            "val and never tested (eval.json will not be written)"
        )
    names = class_names(declared, task, num_classes)
    warn_missing_classes(splits, task, names, fabric.print)
    kwargs = model_kwargs(cfg, num_classes, train_ds[0])
    if "val" not in splits:
        fabric.print(
            "warning: no validation split (data.val_fraction 0?): best.ckpt is the last epoch, "
            "and nothing was selected on held-out data"
        )
    from convitac.models.baselines import SSL_BASELINES, base_name

    baseline = base_name(cfg.model.name)
    if baseline in SSL_BASELINES:
        raise UserError(
            f"{cfg.model.name} is self-supervised: pretrain it with `convitac pretrain "
            f"--model.name {cfg.model.name}`, then fit its linear probe with `convitac probe RUN`"
        )
    encoder = None if baseline else contrastive_encoder_for(cfg, contrastive, kwargs["img_size"])
    extra = {} if baseline else {"contrastive_encoder": encoder}
    model: Any = create_model(cfg.model.name, **kwargs, **extra)
    pre = from_config(cfg.data, train_ds)  # the sensor preprocessing; it travels with the model
    if not is_default(cfg.data):
        model.preprocess = pre
    # Everything is validated (config, data, model, encoder): only now is the run directory touched.
    run_dir = RunDir(cfg, "train", fabric)
    with replacing(run_dir):
        if fabric.is_global_zero:
            write_weights_report(model, run_dir.path)
        spec = {
            "name": cfg.model.name,
            "kwargs": spec_kwargs(kwargs),
            "contrastive": encoder.config if encoder is not None else None,
            "task": task,
            "num_classes": num_classes,
            "class_names": names,
            "input": input_spec(kwargs, None if is_default(cfg.data) else pre),
            "precision": str(getattr(fabric._precision, "precision", "32-true")),
        }
        params_mib = param_mib(model.parameters())
        trainable_mib = param_mib(p for p in model.parameters() if p.requires_grad)
        t = cfg.train
        trainable = [p for p in model.parameters() if p.requires_grad]
        optimizer = build_optimizer(trainable, t.optimizer, t.lr, t.weight_decay, t.momentum)
        speed_options(model, cfg.run, fabric)
        model, optimizer = fabric.setup(model, optimizer)
        device = fabric.device
        amp = autocast_dtype(fabric)

        # Frozen E^c tokens, computed once per split when inputs are not augmented; the same function
        # (and so the same precision) serves training, validation, the final test and `convitac eval`.
        caches: dict[str, torch.Tensor] = {}
        if model.cec is not None and model.cec.cacheable and t.cache_contrastive and not t.augment:
            for name in ("train", "val"):
                if name in splits:
                    # on the module itself: a frozen encoder's forward, nothing for DDP to sync
                    caches[name] = cache_tokens(model.module, splits[name], device, amp)

        loader = training_loader(fabric, train_ds, t.batch_size, cfg.run.seed, cfg.data.num_workers)

        remedies = t.modality_dropout > 0 or t.aux_heads > 0  # the step's own forward
        if remedies:
            model.mark_forward_method("forward_train")  # under DDP too
        drop_codes: dict[int, np.ndarray] = {}  # epoch -> per-sample codes (modality dropout)
        last_aux: dict[str, Any] = {}  # the step's unimodal logits and labels, for OGM-GE

        def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
            v = pre.unit(fabric.to_device(batch["vision"]), "vision")
            tt = pre.unit(fabric.to_device(batch["touch"]), "touch")
            if t.augment:
                v, tt = light_augment(v, t.augment_strength), light_augment(tt, t.augment_strength)
            tokens = caches["train"][batch["index"]].to(device) if "train" in caches else None
            y = fabric.to_device(batch["labels"][task])
            if not remedies:
                logits = model(pre.norm(v, "vision"), pre.norm(tt, "touch"), tokens)
                loss = F.cross_entropy(logits.float(), y, label_smoothing=t.label_smoothing)
                return loss, {"train_acc": float((logits.argmax(1) == y).float().mean())}
            drop = None
            extra: dict[str, float] = {}
            if t.modality_dropout > 0:
                epoch = loader.epoch
                if epoch not in drop_codes:
                    drop_codes.clear()
                    drop_codes[epoch] = modality_drop_codes(
                        len(train_ds), t.modality_dropout, cfg.run.seed, epoch
                    )
                drop = fabric.to_device(torch.as_tensor(drop_codes[epoch][batch["index"].numpy()]))
                extra["dropped"] = float((drop > 0).float().mean())
            logits, aux = model.forward_train(
                pre.norm(v, "vision"), pre.norm(tt, "touch"), tokens, drop
            )
            loss = F.cross_entropy(logits.float(), y, label_smoothing=t.label_smoothing)
            for m, out in aux.items():
                aux_loss = F.cross_entropy(out.float(), y)
                loss = loss + t.aux_heads * aux_loss
                extra[f"aux_loss_{m}"] = float(aux_loss.detach())
            last_aux.update(aux=aux, y=y)
            return loss, {"train_acc": float((logits.argmax(1) == y).float().mean()), **extra}

        def after_backward() -> dict[str, float]:
            assert pair is not None
            out = grad_norms(pair)  # what reached each encoder, before any modulation
            if t.ogm_alpha > 0 and last_aux.get("aux"):
                coeffs = ogm_coefficients(last_aux["aux"], last_aux["y"], t.ogm_alpha)
                modulate(pair, coeffs, t.ogm_noise)
                out.update({f"ogm_coeff_{m}": c for m, c in coeffs.items()})
            return out

        best = {"score": -1.0, "epoch": -1}
        best_path = run_dir.path / "best.ckpt"
        if cfg.run.resume and best_path.is_file():  # a resumed run keeps its best score and file
            kept = load_checkpoint(best_path)
            best.update(score=float(kept.get("val_accuracy", -1.0)), epoch=int(kept["epoch"]))

        pair = encoder_pair(model)  # the gradient that reaches each modality, per step

        def on_epoch_end(epoch: int) -> dict[str, float]:
            if "val" not in splits:
                return {}
            m = evaluate(
                model, splits["val"], task, num_classes, device, 64, caches.get("val"), amp
            )
            mass = attention_mass(model, splits["val"], device, amp, caches.get("val"))
            if m["accuracy"] > best["score"]:  # every rank keeps the score (and so stops alike)
                best.update(score=m["accuracy"], epoch=epoch)
                if fabric.is_global_zero:
                    atomic_save(
                        {
                            "model": inference_state(model),
                            "spec": spec,
                            "epoch": epoch,
                            "val_accuracy": m["accuracy"],
                        },
                        best_path,
                    )
            if on_val is not None:
                on_val(epoch, m["accuracy"])
            return {"val_accuracy": m["accuracy"], "val_macro_f1": m["macro_f1"], **(mass or {})}

        def stop_early(epoch: int) -> str | None:
            """Opt-in early stopping on val (:func:`~convitac.engine.loop.patience_stop`)."""
            if "val" not in splits:
                return None
            return patience_stop(epoch, int(best["epoch"]), best["score"], t.patience, t.min_epochs)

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
            on_epoch_end=on_epoch_end,
            stop_early=stop_early,
            after_backward=after_backward if pair is not None else None,
        )
        if (
            "val" not in splits and fabric.is_global_zero
        ):  # no validation split: best is the last epoch
            atomic_save(
                {
                    "model": inference_state(model),
                    "spec": spec,
                    "epoch": t.epochs - 1,
                },
                best_path,
            )
        fabric.barrier()
        result: dict[str, Any] = {
            "run_dir": run_dir.path,
            "spec": spec,
            "params_mib": params_mib,
            "trainable_mib": trainable_mib,
            "val": None,
            "test": None,
            "epochs_run": int(summary.get("epochs_run", t.epochs)),
        }
        if fabric.is_global_zero:
            # Everything reported comes from best.ckpt, the checkpoint selected on val: the test split
            # is scored once, with the function `convitac eval best.ckpt` uses.
            raw = model.module if hasattr(model, "module") else model
            if hasattr(raw, "strip_training_parts"):  # the export has no mask tokens, aux heads
                raw.strip_training_parts()
            best_ckpt = load_checkpoint(best_path)
            raw.load_state_dict(best_ckpt["model"])
            result["best_epoch"] = int(best_ckpt["epoch"])
            export_model(raw, spec, run_dir.path / "export")
            for name in ("val", "test"):
                if name in splits:
                    result[name] = score(raw, splits[name], task, num_classes, device, amp)
            # modality use on val too: a remedy is chosen on val's swap losses, never test's
            if result["val"] is not None and len(splits["val"]) > 1:
                result["val_reliance"] = reliance(
                    raw, splits["val"], task, num_classes, device, amp, cfg.run.seed, result["val"]
                )
            if result["test"] is not None and len(splits["test"]) > 1:
                result["reliance"] = reliance(
                    raw,
                    splits["test"],
                    task,
                    num_classes,
                    device,
                    amp,
                    cfg.run.seed,
                    result["test"],
                )
            if result["test"] is not None:
                val = {k: v for k, v in (result["val"] or {}).items() if k != "confusion"} or None
                report = eval_report(
                    task,
                    "test",
                    best_path,
                    names,
                    result["test"],
                    best_epoch=result["best_epoch"],
                    val=val,
                    reliance=result.get("reliance"),
                )
                write_eval(run_dir.path, report, f"{spec['name']}, {task}, test (best.ckpt)")
                fabric.print(
                    f"test {task} (best.ckpt, epoch {result['best_epoch'] + 1}): accuracy "
                    f"{result['test']['accuracy']:.3f}, macro-F1 {result['test']['macro_f1']:.3f} "
                    f"(chance {result['test']['chance']:.3f}, n={result['test']['n']})"
                )
                fabric.print(format_confusion(result["test"]["confusion"], names))
                if result.get("reliance"):
                    fabric.print(reliance_line(result["reliance"]))
            write_model_card(run_dir.path / "export", spec, result.get("val"), result.get("test"))
        return result
