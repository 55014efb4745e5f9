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

from convitac.config import TASKS, Config
from convitac.data import create_dataset
from convitac.data.loader import BatchLoader
from convitac.data.sample import ArrayDataset
from convitac.data.transforms import light_augment, normalize, prepare, to_unit
from convitac.engine.checkpoint import atomic_save, export_model, load_encoder
from convitac.engine.evaluate import evaluate, format_confusion
from convitac.engine.loop import (
    RunDir,
    autocast_dtype,
    build_optimizer,
    fit,
    setup_fabric,
    training_loader,
)
from convitac.models import create_model


def task_labels(ds: Any, task: str) -> np.ndarray:
    if isinstance(ds, ArrayDataset):
        return np.asarray(ds.labels[task])
    return np.array([ds[i]["labels"][task] for i in range(len(ds))])


def declared_classes(cfg: Config) -> dict[str, int]:
    """Class counts a dataset defines, whatever subset of classes a split happens to contain."""
    if cfg.data.dataset == "synthetic":
        return {"material": cfg.synthetic.num_materials, "hardness": 2, "roughness": 2, "grasp": 2}
    from convitac.data.real import LOADERS

    loader = LOADERS.get(cfg.data.dataset)
    return dict(loader.num_classes()) if loader is not None else {}


def select_task(
    splits: dict[str, Any], task: str, dataset: str, declared: int = 0
) -> tuple[dict[str, Any], int]:
    """Keep samples that have a label for ``task``; returns the splits and the class count.

    The count is the dataset's ``declared`` one, or more when labels go beyond it.
    """
    if task not in TASKS:
        raise ValueError(f"data.task must be one of {TASKS}, got {task!r}")
    if "train" not in splits:
        raise ValueError(f"dataset {dataset!r} has no 'train' split (splits: {sorted(splits)})")
    out, top = {}, -1
    for name, ds in splits.items():
        y = task_labels(ds, task)
        keep = np.flatnonzero(y >= 0)
        if len(keep) == 0:
            if name == "train":
                raise ValueError(
                    f"dataset {dataset!r} has no {task!r} labels; choose another data.task"
                )
            continue
        out[name] = ds if len(keep) == len(y) else ds.subset(keep)
        top = max(top, int(y[keep].max()))
    return out, max(top + 1, declared, 2)


def model_kwargs(cfg: Config, num_classes: int, sample: dict[str, Any]) -> dict[str, Any]:
    """The registered model's keyword arguments: data shape, then non-null ``model.*`` keys."""
    kw: dict[str, Any] = dict(
        num_classes=num_classes,
        img_size=int(sample["vision"].shape[-1]),
        vision_frames=int(sample["vision"].shape[0]),
        touch_frames=int(sample["touch"].shape[0]),
    )
    m = cfg.model
    for key in (
        "fusion",
        "conditioning",
        "cec_tokens",
        "cec_residual",
        "token_grid",
        "drop_rate",
        "embed_dim",
        "depth",
    ):
        if getattr(m, key) is not None:
            kw[key] = getattr(m, key)
    return kw


@torch.no_grad()
def cache_tokens(
    model: Any, ds: Any, device: torch.device, batch_size: int, dtype: torch.dtype | None
) -> torch.Tensor:
    """Frozen ``E^c`` tokens for every sample of ``ds``: (M, Lq, Dc), kept on the CPU in bf16."""
    chunks = []
    for batch in BatchLoader(ds, batch_size):
        v, t = prepare(batch["vision"].to(device)), prepare(batch["touch"].to(device))
        with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            chunks.append(model.contrastive_tokens(v, t).to(torch.bfloat16).cpu())
    return torch.cat(chunks)


def train(
    cfg: Config, contrastive: str | Path | None = None, splits: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Run Stage 2 and evaluate on the test split.

    Returns ``{"run_dir", "test": metrics, "val": metrics or None, "params_mib", "spec"}``.
    """
    fabric = setup_fabric(cfg.run)
    run_dir = RunDir(cfg, "train", fabric)
    task = cfg.data.task
    splits, num_classes = select_task(
        splits if splits is not None else create_dataset(cfg),
        task,
        cfg.data.dataset,
        declared_classes(cfg).get(task, 0),
    )
    train_ds = splits["train"]
    kwargs = model_kwargs(cfg, num_classes, train_ds[0])
    conditioning = kwargs["conditioning"]
    encoder = None
    if conditioning != "none":
        if contrastive is None:
            raise ValueError(
                f"conditioning {conditioning!r} needs a Stage-1 contrastive encoder: pass "
                "--contrastive-encoder PATH (written by `convitac pretrain`), or train without CEC "
                "with --model.conditioning none"
            )
        encoder = load_encoder(contrastive)
        if encoder.config["img_size"] != kwargs["img_size"]:
            raise ValueError(
                f"contrastive encoder {contrastive} was trained on {encoder.config['img_size']}px frames, "
                f"but data.image_size gives {kwargs['img_size']}px"
            )
    model: Any = create_model(cfg.model.name, **kwargs, contrastive_encoder=encoder)
    spec = {
        "name": cfg.model.name,
        "kwargs": kwargs,
        "contrastive": encoder.config if encoder is not None else None,
        "task": task,
        "num_classes": num_classes,
    }
    params_mib = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    t = cfg.train
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = build_optimizer(trainable, t.optimizer, t.lr, t.weight_decay, t.momentum)
    model, optimizer = fabric.setup(model, optimizer)
    device = fabric.device
    amp = autocast_dtype(fabric)

    caches: dict[str, torch.Tensor] = {}
    if model.cec is not None and t.cache_contrastive and not t.augment:
        for name, ds in splits.items():
            caches[name] = cache_tokens(model, ds, device, max(t.batch_size, 64), amp)

    loader = training_loader(fabric, train_ds, t.batch_size, cfg.run.seed, cfg.data.num_workers)

    def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        v = to_unit(fabric.to_device(batch["vision"]))
        tt = to_unit(fabric.to_device(batch["touch"]))
        if t.augment:
            v, tt = light_augment(v), light_augment(tt)
        tokens = caches["train"][batch["index"]].to(device) if "train" in caches else None
        logits = model(normalize(v), normalize(tt), tokens)
        y = fabric.to_device(batch["labels"][task])
        loss = F.cross_entropy(logits.float(), y, label_smoothing=t.label_smoothing)
        return loss, {"train_acc": float((logits.argmax(1) == y).float().mean())}

    best = {"score": -1.0}

    def on_epoch_end(epoch: int) -> dict[str, float]:
        if "val" not in splits:
            return {}
        m = evaluate(model, splits["val"], task, num_classes, device, 64, caches.get("val"), amp)
        if m["accuracy"] > best["score"] and fabric.is_global_zero:
            best["score"] = m["accuracy"]
            atomic_save(
                {
                    "model": {k: v.cpu() for k, v in model.state_dict().items()},
                    "spec": spec,
                    "epoch": epoch,
                    "val_accuracy": m["accuracy"],
                },
                run_dir.path / "best.ckpt",
            )
        return {"val_accuracy": m["accuracy"], "val_macro_f1": m["macro_f1"]}

    fit(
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
    )
    if "val" not in splits and fabric.is_global_zero:  # no validation split: best is the last epoch
        atomic_save(
            {
                "model": {k: v.cpu() for k, v in model.state_dict().items()},
                "spec": spec,
                "epoch": t.epochs - 1,
            },
            run_dir.path / "best.ckpt",
        )
    fabric.barrier()
    result: dict[str, Any] = {
        "run_dir": run_dir.path,
        "spec": spec,
        "params_mib": params_mib,
        "val": None,
        "test": None,
    }
    if fabric.is_global_zero:
        raw = model.module if hasattr(model, "module") else model
        export_model(raw, spec, run_dir.path / "export")
        for name in ("val", "test"):
            if name in splits:
                # Final numbers run the whole model, frozen encoder included (no token cache).
                result[name] = evaluate(raw, splits[name], task, num_classes, device, 64, None, amp)
        if result["test"] is not None:
            (run_dir.path / "eval.json").write_text(
                json.dumps({k: v for k, v in result["test"].items()}, indent=2)
            )
            fabric.print(
                f"test {task}: accuracy {result['test']['accuracy']:.3f}, macro-F1 {result['test']['macro_f1']:.3f} (chance {result['test']['chance']:.3f}, n={result['test']['n']})"
            )
            fabric.print(format_confusion(result["test"]["confusion"]))
    return result
