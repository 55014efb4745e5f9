"""Subcommands that train, evaluate and export (and the real-dataset data commands)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from convitac.config import Config, config_from_dict
from convitac.errors import MissingFileError, UserError

ALL = ("data", "synthetic", "model", "contrastive", "train", "run")


def cmd_pretrain(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.pretrain import pretrain

    res = pretrain(cfg)
    print(f"contrastive encoder: {res['encoder']}")
    return 0


def cmd_train(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.train import train

    res = train(cfg, args.contrastive_encoder)
    print(f"run directory: {res['run_dir']}")
    return 0


def _run_config(checkpoint: Path) -> dict[str, Any]:
    """The resolved config saved in the run directory of ``checkpoint`` (or ``{}``)."""
    import yaml

    base = checkpoint if checkpoint.is_dir() else checkpoint.parent
    for folder in (base, base.parent):
        f = folder / "config.yaml"
        if f.is_file():
            return yaml.safe_load(f.read_text()) or {}
    return {}


def _data_for(
    path: Path, args: argparse.Namespace, cfg: Config, task: str, spec: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The splits a saved model was trained on (its run's config), with any data flags given.

    A model with no run config beside it (a copied export) needs the data named: ``--config`` or
    ``--data.*`` options; its inputs must match the model's image size and frame counts.
    """
    from convitac.config import override
    from convitac.data import create_dataset
    from convitac.engine.train import select_task

    saved = _run_config(path)
    flags = [k for k in vars(args) if k.startswith(("data.", "synthetic.")) and k != "data.task"]
    if not saved and not args.config and not flags:
        raise UserError(
            f"{path} has no run config.yaml beside it (a copied export?), so the data it was "
            "trained on is unknown: name the data to score with --config PRESET_OR_YAML or "
            "--data.dataset NAME --data.root DIR (and --data.image_size etc.)"
        )
    if saved and not args.config:  # evaluate on the data the model was trained for
        base = config_from_dict({k: v for k, v in saved.items() if k in ("data", "synthetic")})
        for section in ("data", "synthetic"):
            setattr(cfg, section, getattr(base, section))
        for key, value in vars(args).items():
            if key.startswith(("data.", "synthetic.")):
                override(cfg, key, value)
    cfg.data.task = task
    splits, _ = select_task(create_dataset(cfg), task, cfg.data.dataset)
    if args.split not in splits:
        raise UserError(
            f"no {args.split!r} split in dataset {cfg.data.dataset!r} (have {sorted(splits)})"
        )
    if spec is not None:
        check_inputs(spec, splits[args.split][0], f"{cfg.data.dataset}/{args.split}")
    return splits


def check_inputs(spec: dict[str, Any], sample: dict[str, Any], source: str) -> None:
    """The data's frame size and counts must be the model's (else a message, not a traceback)."""
    kw = spec.get("kwargs", {})
    inp = spec.get("input") or {}
    want = (
        inp.get("vision_frames", kw.get("vision_frames")),
        inp.get("touch_frames", kw.get("touch_frames")),
        inp.get("image_size", kw.get("img_size")),
    )
    got = (sample["vision"].shape[0], sample["touch"].shape[0], sample["vision"].shape[-1])
    if None in want or tuple(want) == got:
        return
    raise UserError(
        f"{source} gives {got[0]}+{got[1]} frames of {got[2]} px, but the model takes "
        f"{want[0]}+{want[1]} frames of {want[2]} px: set --data.vision_frames {want[0]} "
        f"--data.touch_frames {want[1]} --data.image_size {want[2]}"
    )


def cmd_eval(args: argparse.Namespace, cfg: Config) -> int:
    import torch

    from convitac.engine.checkpoint import load_model_and_spec
    from convitac.engine.evaluate import eval_report, format_confusion, precision_dtype, score

    path = Path(args.checkpoint)
    model, spec = load_model_and_spec(path)
    asked = getattr(args, "data.task", None)
    if asked is not None and asked != spec["task"]:
        raise UserError(
            f"--data.task {asked}: {path} was trained for {spec['task']!r} and scores only that task"
        )
    splits = _data_for(path, args, cfg, spec["task"], spec)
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
    print(
        f"{path} on {cfg.data.dataset}/{args.split} ({spec['task']}, n={m['n']}, "
        f"precision {precision or '32-true'})"
    )
    print(
        f"| metric | value |\n|---|---|\n| accuracy | {m['accuracy']:.4f} |\n| macro-F1 | {m['macro_f1']:.4f} |\n| chance (majority) | {m['chance']:.4f} |\n| samples/s | {m['samples_per_s']:.0f} |"
    )
    print("confusion matrix (rows: true class, columns: predicted)")
    print(format_confusion(m["confusion"], spec.get("class_names")))
    if args.out:
        report = eval_report(
            spec["task"],
            args.split,
            path,
            spec.get("class_names"),
            m,
            dataset=cfg.data.dataset,
            precision=precision or "32-true",
        )
        Path(args.out).write_text(json.dumps(report, indent=2))
    return 0


def _model_path(path: Path) -> Path:
    """A run directory means its export; a checkpoint or export directory is taken as is."""
    if path.is_dir() and (path / "export" / "config.json").is_file():
        return path / "export"
    return path


def cmd_explain(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.checkpoint import load_model_and_spec
    from convitac.explain.report import explain, format_scores, label_of

    paths = [Path(args.model)] + ([Path(args.compare)] if args.compare else [])
    loaded = [load_model_and_spec(_model_path(p)) for p in paths]
    tasks = {spec["task"] for _, spec in loaded}
    if len(tasks) > 1:
        raise UserError(f"--compare needs models of one task, got {sorted(tasks)}")
    task = tasks.pop()
    splits = _data_for(_model_path(paths[0]), args, cfg, task, loaded[0][1])
    entries: list[tuple[str, Any]] = []
    for (model, spec), p in zip(loaded, paths, strict=True):
        label = label_of(spec)
        if any(label == e[0] for e in entries):
            label = f"{label} ({p.name})"
        entries.append((label, model))
    # sws/add/concat and CEC-or-not ordered as given; the no-CEC model first reads like the paper
    entries.sort(key=lambda e: e[0] != "without CEC")
    names = None
    if cfg.data.dataset == "synthetic" and task == "material":
        from convitac.data import world_from_config

        names = list(world_from_config(cfg.data, cfg.synthetic).materials.names)
    res = explain(
        entries,
        splits[args.split],
        args.out,
        n=args.n,
        max_score=args.max_score,
        contact_radius=args.contact_radius,
        class_names=names,
        task=task,
    )
    if res["scores"]:
        print(format_scores(res["scores"]))
    else:
        print("no ground-truth contact in this data: pictures only")
    print("wrote " + ", ".join(str(f) for f in res["files"]))
    return 0


def cmd_bench(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.bench import bench, format_bench, write_bench

    if args.config:  # a preset or YAML gives the defaults; explicit flags still win
        args.model = args.model or cfg.model.name
        args.image_size = args.image_size or cfg.data.image_size
        args.frames = args.frames or cfg.data.vision_frames
    args.model = args.model or "convitac_small"
    args.image_size = args.image_size or 224
    args.frames = args.frames or 2
    rows = bench(
        model=args.model,
        image_size=args.image_size,
        frames=args.frames,
        batch_size=args.batch_size,
        repeats=args.repeats,
        precisions=args.precisions,
        device=args.device,
    )
    print(
        f"{args.model} at {args.image_size} px, {args.frames}+{args.frames} frames, median of "
        f"{args.repeats} interleaved repeats (warm-up excluded), on {args.device}:"
    )
    print(format_bench(rows))
    if args.out:
        print(f"wrote {write_bench(rows, args.out)}")
    return 0


def cmd_export(args: argparse.Namespace, cfg: Config) -> int:
    import shutil

    from convitac.engine.checkpoint import export_model, load_model_and_spec

    src = _model_path(Path(args.checkpoint))
    model, spec = load_model_and_spec(src)
    out = Path(args.out) if args.out else (src if src.is_dir() else src.parent / "export")
    if not (out.resolve() == src.resolve()):
        export_model(model, spec, out)
        if src.is_dir() and (src / "README.md").is_file():
            shutil.copyfile(src / "README.md", out / "README.md")  # the model card travels too
    if args.format == "onnx":
        from convitac.export_onnx import export_onnx, onnx_parity

        path = export_onnx(model, spec, out / "model.onnx")
        diff = onnx_parity(model, path)
        print(
            f"exported {path} (dynamic batch); onnxruntime vs PyTorch max |logit diff| {diff:.2e}"
        )
    else:
        print(f"exported {out / 'model.safetensors'} and {out / 'config.json'}")
    return 0


def cmd_predict(args: argparse.Namespace, cfg: Config) -> int:
    import numpy as np

    from convitac.engine.evaluate import format_confusion
    from convitac.predict import Predictor, predict_videos, read_manifest, timed, write_predictions

    predictor = Predictor.from_pretrained(args.model)
    forms = [
        bool(args.vision or args.touch),
        bool(args.manifest),
        bool(args.vision_video or args.touch_video),
    ]
    if sum(forms) != 1:
        raise UserError(
            "give exactly one input: --vision/--touch frames, --manifest CSV, or "
            "--vision-video/--touch-video"
        )
    gold: list[int | None] = []
    if forms[0]:
        if not (args.vision and args.touch):
            raise UserError("--vision and --touch go together (one sample's frames)")
        pred, seconds = timed(predictor, args.vision, args.touch, args.top_k)
        pred.source = {"vision": ";".join(args.vision), "touch": ";".join(args.touch)}
        preds = [pred]
    elif forms[1]:

        def manifest() -> tuple[list[Any], list[Any]]:
            rows, v, t = read_manifest(Path(args.manifest), predictor)
            return rows, predictor.predict_batch(v, t, args.top_k)

        (rows, preds), seconds = timed(manifest)
        for p, r in zip(preds, rows, strict=True):
            p.source = {"row": r["row"]}
        gold = [r["label"] for r in rows]
    else:
        if not (args.vision_video and args.touch_video):
            raise UserError("--vision-video and --touch-video go together")
        labels = Path(args.labels) if args.labels else None
        (preds, gold), seconds = timed(
            predict_videos,
            predictor,
            Path(args.vision_video),
            Path(args.touch_video),
            args.stride,
            args.pair,
            args.top_k,
            labels,
        )
    for p, g in zip(preds, gold, strict=False):
        if g is not None:
            p.source["true"] = (
                predictor.class_names[g] if 0 <= g < len(predictor.class_names) else g
            )
    print(f"{'input':<28} {'class':<16} {'prob':>6}  top-{args.top_k}")
    for p in preds[: args.show]:
        where = ", ".join(f"{k}={v}" for k, v in p.source.items())[:28]
        top = ", ".join(f"{n} {q:.2f}" for n, q in p.top)
        print(f"{where:<28} {p.name:<16} {p.probability:>6.3f}  {top}")
    if len(preds) > args.show:
        print(f"... {len(preds) - args.show} more")
    print(
        f"{len(preds)} prediction(s) in {seconds:.2f} s ({len(preds) / max(seconds, 1e-9):.1f}/s, decoding included)"
    )
    known = [(p.label, g) for p, g in zip(preds, gold, strict=False) if g is not None]
    if known:
        k = len(predictor.class_names)
        cm = np.zeros((k, k), dtype=int)
        for pred_label, true_label in known:
            cm[true_label, pred_label] += 1
        acc = float(np.trace(cm) / cm.sum())
        print(f"accuracy {acc:.3f} on {len(known)} labelled input(s); confusion (rows = true):")
        print(format_confusion(cm.tolist(), predictor.class_names))
    if args.out:
        print(f"wrote {write_predictions(preds, Path(args.out))}")
    return 0


def cmd_study(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.experiments.study import run_study

    variants = [v for item in args.variants for v in item.split(",") if v] + list(args.variant)
    res = run_study(cfg, variants, args.seeds, args.out, args.reference, cfg.run.progress)
    print(res["files"]["md"].read_text())
    print("files: " + ", ".join(str(f) for f in res["files"].values()))
    return 0


def cmd_probe(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.probe import probe

    res = probe(cfg, args.run)
    print(f"probe directory: {res['run_dir']}")
    return 0


def cmd_tables(args: argparse.Namespace, cfg: Config) -> int:
    import shlex
    import sys

    from convitac.experiments.tables import TABLE_IDS, run_tables

    tables: list[int | str] = []
    for t in args.table:
        tables += list(TABLE_IDS) if t == "all" else [int(t) if t.isdigit() else t]
    overrides = {k: v for k, v in vars(args).items() if "." in k}
    command = "convitac " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
    res = run_tables(
        tables, args.data, args.seeds, args.budget, args.out, overrides, cfg.run.progress, command
    )
    for tid, f in res["files"].items():
        if tid != "readme":
            print(f["md"].read_text())
    print(f"tables written to {args.out} in {res['wall_s']:.0f} s (see {res['files']['readme']})")
    return 0


def _apply_dataset_flags(
    args: argparse.Namespace, cfg: Config, allowed: tuple[str, ...] = ()
) -> None:
    if args.dataset:
        cfg.data.dataset = args.dataset
    if args.root:
        cfg.data.root = args.root
    from convitac.data.real import LOADERS

    names = sorted(LOADERS) + list(allowed)
    if cfg.data.dataset not in names:
        raise UserError(f"--dataset must be one of {names}, got {cfg.data.dataset!r}")
    if not cfg.data.root:
        raise UserError(f"--root is needed: the {cfg.data.dataset} directory")
    root = Path(cfg.data.root)
    if not root.exists():
        raise MissingFileError(f"--root {root} does not exist")
    if root.is_file() and not (cfg.data.dataset == "folder" and root.suffix == ".csv"):
        raise UserError(f"--root {root} is a file; expected the {cfg.data.dataset} directory")


def cmd_data_prepare(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data.real import prepare

    _apply_dataset_flags(args, cfg)
    out = prepare(cfg.data.dataset, cfg.data, args.out, progress=cfg.run.progress)
    print(f"cache ready: train with --data.dataset {cfg.data.dataset} --data.cache {out}")
    return 0


def cmd_data_verify(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data.index import format_problems
    from convitac.data.real import verify

    _apply_dataset_flags(args, cfg, allowed=("folder",))
    if cfg.data.dataset == "folder":
        return _verify_folder(cfg)
    entries, problems = verify(cfg.data.dataset, cfg.data)
    if problems:
        print(format_problems(problems, cfg.data.dataset, cfg.data.root or ""))
        return 1
    print(f"{cfg.data.dataset} at {cfg.data.root}: OK, {len(entries)} samples, no problems")
    return 0


def _verify_folder(cfg: Config) -> int:
    """Every manifest rule (columns, labels within declared classes, split names, no object in two
    splits, no duplicate rows, equal frame counts), then every image decoded once."""
    import numpy as np

    from convitac.data.folder import DataError, FolderDataset
    from convitac.engine.train import warn_missing_classes

    try:
        ds = FolderDataset(str(cfg.data.root), allow_duplicates=cfg.data.allow_duplicates)
    except DataError as e:
        print(f"problem: {e}")
        return 1
    problems = []
    sizes: dict[str, set[tuple[int, ...]]] = {"vision": set(), "touch": set()}
    for i in range(len(ds)):
        try:
            s = ds[i]
        except DataError as e:
            problems.append(str(e))
            continue
        sizes["vision"].add(tuple(s["vision"].shape[-2:]))
        sizes["touch"].add(tuple(s["touch"].shape[-2:]))
    for p in problems[:20]:
        print(f"problem: {p}")
    if len(problems) > 20:
        print(f"... and {len(problems) - 20} more")
    splits = {n: [ds.rows[i] for i in idx] for n, idx in ds.splits().items()}
    print(
        f"folder at {ds.manifest}: {len(ds)} samples ("
        + ", ".join(f"{n} {len(r)}" for n, r in splits.items())
        + f"), {ds.vision_frames}+{ds.touch_frames} frames, frame sizes "
        + ", ".join(f"{m} {sorted(v)}" for m, v in sizes.items())
    )
    for task, names in ds.classes.items():
        labelled = {n: np.array([r["labels"][task] for r in rows]) for n, rows in splits.items()}
        if not any((y >= 0).any() for y in labelled.values()):
            continue
        print(f"{task}: {len(names)} classes ({', '.join(names)})")
        warn_missing_classes(labelled, task, names)
    if problems:
        print(f"{len(problems)} problem(s)")
        return 1
    print("OK, no problems")
    return 0


def register(sub: Any, command: Callable[..., argparse.ArgumentParser], dsub: Any) -> None:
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
    p.add_argument("checkpoint", help="best.ckpt / last.ckpt, or an export directory")
    p.add_argument("--split", default="test", help="which split to score")

    p.add_argument("--out", default=None, help="also write the metrics as JSON here")
    for name, help_text, handler in (
        (
            "prepare",
            "decode a real dataset once into a resized uint8 cache (resumable)",
            cmd_data_prepare,
        ),
        (
            "verify",
            "check a real dataset tree and list every problem (exit 1 if any)",
            cmd_data_verify,
        ),
    ):
        p = command(name, help_text, handler, ("data", "run"), None, dsub)
        p.add_argument(
            "--dataset",
            default=None,
            help="touch_and_go | objectfolder_real | feeling_of_success"
            + (" | folder (your own manifest.csv)" if name == "verify" else ""),
        )
        p.add_argument("--root", default=None, help="the dataset directory as downloaded")
        if name == "prepare":
            p.add_argument("--out", required=True, help="cache directory")
    p = command(
        "study",
        "variants x seeds: train each variant on each seed's world, select on val, test once, "
        "compare in pairs (results.csv, results.md, study.png; resumable)",
        cmd_study,
        ALL,
        "demo",
    )
    p.add_argument(
        "--variants",
        nargs="+",
        default=["no_cec,learned,random_frozen,cec"],
        help="built-in variants, comma- or space-separated: no_cec, learned, random_frozen, cec, "
        "cec_residual, cec_per_modality_proj, cec_stage1_aug",
    )
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="a custom variant NAME:section.key=value,... (repeatable)",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="seeds")
    p.add_argument(
        "--reference",
        default=None,
        help="variant the others are paired against (default: the first)",
    )
    p.add_argument("--out", required=True, help="study directory (a rerun skips finished cells)")
    p = command(
        "probe",
        "fit the frozen linear probe of a self-supervised baseline (vt_cmc, ssvtp, mvitac), "
        "selected on val",
        cmd_probe,
        ("data", "synthetic", "probe", "run"),
        None,
    )
    p.add_argument(
        "run", help="a `convitac pretrain --model.name vt_cmc|ssvtp|mvitac` run directory"
    )
    p = command(
        "tables",
        "the paper's Tables I-V: rows x columns x seeds, selected on val, paired against the "
        "table's reference, beside the paper's numbers (resumable)",
        cmd_tables,
        (*ALL, "probe"),
        None,
    )
    p.add_argument(
        "--table", nargs="+", default=["all"], help="1 2 3 4 5, all, or a table YAML path"
    )
    p.add_argument(
        "--data",
        default="synthetic",
        help="synthetic | touch_and_go | objectfolder_real | feeling_of_success (real datasets "
        "read --data.cache or --data.root)",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds")
    p.add_argument("--budget", default="smoke", help="smoke | demo | paper")
    p.add_argument("--out", required=True, help="output directory (a rerun skips finished cells)")
    p = command(
        "explain",
        "Grad-CAM per modality, CEC attention and PCA, scored against the true contact",
        cmd_explain,
        ("data", "synthetic"),
        None,
    )
    p.add_argument("model", help="a run directory, best.ckpt or an export directory")
    p.add_argument("--compare", default=None, help="a second model (e.g. the run without CEC)")
    p.add_argument("--split", default="test", help="which split to explain and score")
    p.add_argument("--n", type=int, default=16, help="samples in the pictures")
    p.add_argument("--max-score", type=int, default=None, help="score at most this many samples")
    p.add_argument(
        "--contact-radius",
        type=float,
        default=0.12,
        help="vision contact region: disc around the sensor tip, radius as a share of the image side",
    )
    p.add_argument("--out", required=True, help="output directory")
    p = command(
        "bench",
        "parameters, latency and throughput with and without CEC",
        cmd_bench,
        ("data", "model"),
        None,
    )
    p.add_argument(
        "--model", default=None, help="a registered ConViTac model (default: convitac_small)"
    )
    p.add_argument("--image-size", type=int, default=None, help="frame side (default: 224)")
    p.add_argument("--frames", type=int, default=None, help="frames per modality (default: 2)")
    p.add_argument("--batch-size", type=int, default=8, help="batch of the throughput run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="also write the rows to FILE.csv or FILE.json")
    p = command(
        "export",
        "write model.safetensors + config.json (and model.onnx with --format onnx)",
        cmd_export,
    )
    p.add_argument("checkpoint", help="a run directory, best.ckpt or an export directory")
    p.add_argument("--out", default=None, help="export directory (default: the run's export/)")
    p.add_argument("--format", choices=["safetensors", "onnx"], default="safetensors")
    p = command(
        "predict",
        "predict with a trained model on frames, a manifest, or a camera + tactile video pair",
        cmd_predict,
    )
    p.add_argument("model", help="a run directory, best.ckpt or an export directory")
    p.add_argument("--vision", nargs="+", default=None, help="one sample's camera frames")
    p.add_argument("--touch", nargs="+", default=None, help="one sample's tactile frames")
    p.add_argument(
        "--manifest", default=None, help="a folder-format manifest.csv (labels optional)"
    )
    p.add_argument("--vision-video", default=None, help="camera video (mp4, ...)")
    p.add_argument("--touch-video", default=None, help="tactile video")
    p.add_argument(
        "--labels", default=None, help="per-frame labels CSV for the videos (frame, TASK)"
    )
    p.add_argument("--stride", type=int, default=1, help="frames between video windows")
    p.add_argument("--pair", default="index", help="pair video frames by 'index' or 'time'")
    p.add_argument("--top-k", type=int, default=3)
    p.add_argument("--show", type=int, default=20, help="rows printed on stdout")
    p.add_argument("--out", default=None, help="write every prediction to FILE.csv or FILE.jsonl")
