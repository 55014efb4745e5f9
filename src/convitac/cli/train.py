"""``convitac pretrain``, ``train`` and ``eval``: the two stages, and scoring a saved model."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from convitac.cli.options import ALL, Commands, given_options
from convitac.config import Config
from convitac.errors import UserError


def cmd_pretrain(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.preflight import preflight
    from convitac.engine.pretrain import pretrain

    res = pretrain(preflight(cfg, "pretrain"))
    print(f"contrastive encoder: {res['encoder']}")
    return 0


def cmd_train(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.preflight import preflight
    from convitac.engine.train import train

    res = train(preflight(cfg, "train", args.contrastive_encoder), args.contrastive_encoder)
    print(f"run directory: {res['run_dir']}")
    return 0


def cmd_eval(args: argparse.Namespace, cfg: Config) -> int:
    import torch

    from convitac.engine.checkpoint import load_model_and_spec
    from convitac.engine.evaluate import (
        collapse_warning,
        eval_report,
        format_confusion,
        precision_dtype,
        score,
    )
    from convitac.engine.saved import data_for_model, model_path

    path = model_path(Path(args.checkpoint))
    model, spec = load_model_and_spec(path)
    if spec.get("task") is None:
        raise UserError(
            f"{path} is a self-supervised pretraining export with no classifier: fit its probe "
            "with `convitac probe RUN` and evaluate RUN/probe-*/export"
        )
    asked = getattr(args, "data.task", None)
    if asked is not None and asked != spec["task"]:
        raise UserError(
            f"--data.task {asked}: {path} was trained for {spec['task']!r} and scores only that task"
        )
    splits = data_for_model(
        path,
        cfg,
        spec["task"],
        args.split,
        given_options(args, "data", "synthetic"),
        bool(args.config),
        spec,
        args.map_classes,
    )
    # The same scoring function and precision as the run's own final evaluation (eval.json).
    # (--precision overrides it.)
    precision = getattr(args, "run.precision", None) or spec.get("precision")
    m = score(
        model,
        splits[args.split],
        spec["task"],
        spec["num_classes"],
        "cuda" if torch.cuda.is_available() else "cpu",
        precision_dtype(precision),
    )
    from convitac.engine.modality import reliance, reliance_line

    split = splits[args.split]
    rel = (
        reliance(
            model,
            split,
            spec["task"],
            spec["num_classes"],
            "cuda" if torch.cuda.is_available() else "cpu",
            precision_dtype(precision),
            args.reliance_seed,
            m,
        )
        if len(split) > 1
        else None
    )
    if args.out:  # written before anything is printed: a closed pipe cannot lose it
        report = eval_report(
            spec["task"],
            args.split,
            path,
            spec.get("class_names"),
            m,
            dataset=cfg.data.dataset,
            precision=precision or "32-true",
            reliance=rel,
        )
        Path(args.out).write_text(json.dumps(report, indent=2))
    print(
        f"{path} on {cfg.data.dataset}/{args.split} ({spec['task']}, n={m['n']}, "
        f"precision {precision or '32-true'})"
    )
    print(
        f"| metric | value |\n|---|---|\n| accuracy | {m['accuracy']:.4f} |\n| macro-F1 | {m['macro_f1']:.4f} |\n| chance (majority) | {m['chance']:.4f} |\n| samples/s | {m['samples_per_s']:.0f} |"
    )
    print("confusion matrix (rows: true class, columns: predicted)")
    print(format_confusion(m["confusion"], spec.get("class_names")))
    if rel is not None:
        print(reliance_line(rel))
    warning = collapse_warning(m["confusion"], spec.get("class_names"), args.split)
    if warning:
        print(warning)
    return 0


def register(cmds: Commands) -> None:
    command = cmds.add
    command("pretrain", "Stage 1: SimCLR-pretrain the contrastive encoder", cmd_pretrain, ALL, None)
    p = command(
        "train",
        "Stage 2: train a classifier (ConViTac with or without CEC) and evaluate it",
        cmd_train,
        ALL,
        None,
    )
    p.add_argument(
        "--contrastive-encoder", default=None, help="Stage-1 encoder file or pretrain run directory"
    )
    p = command(
        "eval",
        "evaluate a checkpoint or export directory",
        cmd_eval,
        ("data", "synthetic", "run"),
        None,
    )
    p.add_argument(
        "checkpoint", help="a run directory, best.ckpt / last.ckpt, or an export directory"
    )
    p.add_argument("--split", default="test", help="which split to score")
    p.add_argument(
        "--map-classes",
        action="store_true",
        help="map the data's classes onto the model's by name when they are declared in another "
        "order (else that is an error)",
    )

    p.add_argument("--out", default=None, help="also write the metrics as JSON here")
    p.add_argument(
        "--reliance-seed",
        type=int,
        default=0,
        help="seed of the derangement that gives each sample another sample's frames (modality "
        "use: accuracy with touch or vision swapped, or replaced by the split's mean frame)",
    )
