"""The frozen linear probe of a self-supervised baseline (``convitac probe RUN``).

The pretrained encoders (``RUN/export``, written by ``convitac pretrain --model.name vt_cmc``)
are frozen; their pooled features (``probe.features``: ``concat``, ``touch`` or ``vision``) are
computed once per split, and a linear classifier is trained on them. Two presets follow the
published protocols (BASELINES.md section 7):

- ``mvitac`` (default; Tables I and II copy MViTac's rows): concat features, Adam lr 1e-3,
  weight decay 1e-6, StepLR(10, 0.9), 100 epochs, batch 256;
- ``touch_and_go``: touch features, SGD lr 1.0, momentum 0.9, no weight decay, 60 epochs, lr x0.2
  at epochs 30, 40 and 50, batch 256.

Selection is on val: the epoch with the best val accuracy gives the probe, which is put in the
model's head, exported, and scored once on test with the function every other number uses. The
published baselines reported the best *test* accuracy over epochs; that number is recorded too,
labelled ``best_test_over_epochs``, and is never the headline.

Features are computed without augmentation (their probes train on augmented crops): the encoders
are frozen, so caching makes a 100-epoch probe cost one pass over the data.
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
from convitac.data.loader import BatchLoader
from convitac.data.preprocess import model_inputs
from convitac.data.tasks import declared_names, select_task, task_labels
from convitac.engine.checkpoint import export_model, load_model_and_spec
from convitac.engine.evaluate import format_confusion
from convitac.engine.modality import score_splits
from convitac.errors import MissingFileError, UserError

PRESETS: dict[str, dict[str, Any]] = {
    "mvitac": dict(
        features="concat",
        optimizer="adam",
        lr=1e-3,
        weight_decay=1e-6,
        epochs=100,
        milestones=None,
        step_size=10,
        gamma=0.9,
    ),
    "touch_and_go": dict(
        features="touch",
        optimizer="sgd",
        lr=1.0,
        weight_decay=0.0,
        epochs=60,
        milestones=(30, 40, 50),
        step_size=None,
        gamma=0.2,
    ),
}


def probe_settings(cfg: Config) -> dict[str, Any]:
    if cfg.probe.preset not in PRESETS:
        raise UserError(f"probe.preset must be one of {sorted(PRESETS)}, got {cfg.probe.preset!r}")
    s = dict(PRESETS[cfg.probe.preset], batch_size=cfg.probe.batch_size)
    for key in ("features", "epochs", "lr"):
        if getattr(cfg.probe, key) is not None:
            s[key] = getattr(cfg.probe, key)
    return s


@torch.no_grad()
def frozen_features(
    model: Any, ds: Any, device: torch.device, batch_size: int = 64
) -> torch.Tensor:
    """``model.forward_features`` for every sample of ``ds`` (eval mode): (M, dim) on the CPU."""
    model.eval()
    out = []
    for batch in BatchLoader(ds, batch_size):
        v, t = (
            model_inputs(model, batch["vision"].to(device), "vision"),
            model_inputs(model, batch["touch"].to(device), "touch"),
        )
        out.append(model.forward_features(v, t).float().cpu())
    return torch.cat(out)


def _pretrained_export(path: Path) -> Path:
    """A pretraining run directory (its ``export/``) or an export directory itself."""
    for cand in (path / "export", path):
        if (cand / "config.json").is_file():
            return cand
    raise MissingFileError(
        f"{path} holds no pretrained export (expected {path / 'export' / 'config.json'}, written by "
        "`convitac pretrain --model.name vt_cmc|ssvtp|mvitac`)"
    )


def probe(
    cfg: Config,
    pretrained: str | Path,
    splits: dict[str, Any] | None = None,
    out_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Fit the linear probe on a pretrained baseline; returns metrics and the output directory.

    Output: ``RUN/probe-<task>-<features>/`` with ``probe.json`` (settings, per-epoch val and test
    accuracy, the val-selected epoch, val and test metrics of the selected probe, and
    ``best_test_over_epochs``), ``eval.json`` and ``export/`` (encoders + probe, a normal model).
    ``out_dir`` puts ``probe-.../`` there instead of beside the pretraining run (``tune``'s trials,
    which probe one pretraining with several settings at once).
    """
    from convitac.models import create_model, param_mib

    validate(cfg)
    source = _pretrained_export(Path(pretrained))
    pre_model: Any
    pre_model, pre_spec = load_model_and_spec(source)
    if pre_spec.get("stage") != "pretrain":
        raise UserError(
            f"{source} is not a self-supervised pretraining export (spec stage "
            f"{pre_spec.get('stage')!r})"
        )
    s = probe_settings(cfg)
    task = cfg.data.task
    declared = declared_names(cfg)
    splits, num_classes = select_task(
        splits if splits is not None else create_dataset(cfg),
        task,
        cfg.data.dataset,
        len(declared.get(task, [])),
    )
    sample = splits["train"][0]
    kwargs = dict(pre_spec["kwargs"])
    for name, got in (
        ("img_size", sample["vision"].shape[-1]),
        ("vision_frames", sample["vision"].shape[0]),
        ("touch_frames", sample["touch"].shape[0]),
    ):
        if name in kwargs and int(kwargs[name]) != int(got):
            raise UserError(
                f"{source} was pretrained with {name} {kwargs[name]}, the data gives {int(got)}"
            )
    kwargs.update(
        num_classes=num_classes, probe_features=s["features"], pretraining=False, num_samples=0
    )
    torch.manual_seed(cfg.run.seed)
    model: Any = create_model(pre_spec["name"], **kwargs)
    encoders = pre_model.encoder_state()
    wanted = set(model.encoder_state())
    if wanted - set(encoders):
        raise UserError(
            f"{source} lacks encoder tensors, e.g. {sorted(wanted - set(encoders))[:4]}"
        )
    if cfg.probe.trunk == "pretrained":
        model.load_state_dict(encoders, strict=False)  # the head stays the probe's fresh init
    # probe.trunk random: the control, the same probe on the architecture's random (seeded) init
    device = torch.device(
        "cuda" if torch.cuda.is_available() and cfg.run.accelerator != "cpu" else "cpu"
    )
    model.to(device).eval()
    feats = {n: frozen_features(model, ds, device) for n, ds in splits.items()}
    labels = {n: torch.as_tensor(task_labels(ds, task)) for n, ds in splits.items()}

    head = model.head
    params = list(head.parameters())
    if s["optimizer"] == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(
            params, lr=s["lr"], momentum=0.9, weight_decay=s["weight_decay"]
        )
    else:
        opt = torch.optim.Adam(params, lr=s["lr"], weight_decay=s["weight_decay"])
    if s["milestones"]:
        sched: Any = torch.optim.lr_scheduler.MultiStepLR(opt, list(s["milestones"]), s["gamma"])
    else:
        sched = torch.optim.lr_scheduler.StepLR(opt, s["step_size"], s["gamma"])
    g = torch.Generator().manual_seed(cfg.run.seed)
    x_train, y_train = feats["train"].to(device), labels["train"].to(device)
    history: list[dict[str, Any]] = []
    best, best_state, selected = -1.0, None, 0
    for epoch in range(int(s["epochs"])):
        head.train()
        order = torch.randperm(len(x_train), generator=g).to(device)
        for i in range(0, len(order), s["batch_size"]):
            idx = order[i : i + s["batch_size"]]
            loss = F.cross_entropy(head(x_train[idx]), y_train[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        sched.step()
        head.eval()
        row: dict[str, Any] = {"epoch": epoch, "train_loss": float(loss.detach())}
        with torch.no_grad():
            for name in ("val", "test"):
                if name in feats:
                    pred = head(feats[name].to(device)).argmax(1).cpu()
                    row[f"{name}_accuracy"] = float((pred == labels[name]).float().mean())
        history.append(row)
        # Selected on val; without a val split the last epoch (nothing is ever selected on test).
        key = row["val_accuracy"] if "val" in feats else float(epoch)
        if key > best:
            best, best_state = key, {k: v.detach().clone() for k, v in head.state_dict().items()}
            selected = epoch
    assert best_state is not None
    head.load_state_dict(best_state)
    root = (
        Path(out_dir)
        if out_dir is not None
        else source.parent
        if source.name == "export"
        else source
    )
    out = root / (
        f"probe-{task}-{s['features']}" + ("-random-trunk" if cfg.probe.trunk == "random" else "")
    )
    from convitac.data.tasks import class_names
    from convitac.engine.train import input_spec

    names = class_names(declared, task, num_classes)
    spec = {
        "name": pre_spec["name"],
        "kwargs": kwargs,
        "contrastive": None,
        "task": task,
        "num_classes": num_classes,
        "class_names": names,
        "input": input_spec(kwargs),
        "precision": "32-true",
        "stage": "probe",
    }
    model.eval()
    export_model(model, spec, out / "export")
    cfg.save(out / "config.yaml")  # what `convitac eval` of the export reads for its data
    result: dict[str, Any] = {
        "run_dir": out,
        "best_epoch": selected,
        "epochs_run": int(s["epochs"]),  # every probe epoch runs; the best on val is kept
        # scored as train scores: val and test once, and each one's modality use
        **score_splits(model, splits, task, num_classes, device, None, cfg.run.seed),
    }
    from convitac.engine.checkpoint import write_model_card

    write_model_card(out / "export", spec, result["val"], result["test"])
    tests = [r["test_accuracy"] for r in history if "test_accuracy" in r]
    report = {
        "pretrained": str(source),
        "task": task,
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.items()},
        "preset": cfg.probe.preset,
        "selected_epoch": selected,
        "selection": "best val accuracy" if "val" in splits else "last epoch (no val split)",
        "val": result["val"],
        "test": result["test"],
        "best_test_over_epochs": {
            "accuracy": float(np.max(tests)) if tests else None,
            "epoch": int(np.argmax(tests)) if tests else None,
            "note": "what the published baselines reported; selected on test, not our headline",
        },
        "history": history,
    }
    (out / "probe.json").write_text(json.dumps(report, indent=2))
    if result["test"] is not None:
        from convitac.engine.evaluate import eval_report, write_eval

        report_test = eval_report(
            task, "test", out / "export", names, result["test"], best_epoch=selected,
            reliance=result.get("reliance"),
        )  # fmt: skip
        write_eval(out, report_test, f"probe {pre_spec['name']}, {task}, test")
        print(
            f"probe {pre_spec['name']} {task} ({s['features']} features, {cfg.probe.preset} protocol, "
            f"epoch {selected + 1} selected on val): test accuracy {result['test']['accuracy']:.3f}, "
            f"macro-F1 {result['test']['macro_f1']:.3f} (chance {result['test']['chance']:.3f}); "
            f"best test over epochs {report['best_test_over_epochs']['accuracy']:.3f} (selected on "
            "test: the published protocol, not a headline)"
        )
        print(format_confusion(result["test"]["confusion"], names))
    result["best_test_over_epochs"] = report["best_test_over_epochs"]["accuracy"]
    result["params_mib"] = param_mib(model.parameters())
    result["trainable_mib"] = param_mib(head.parameters())
    return result
