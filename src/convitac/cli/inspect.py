"""``convitac list``, ``explain`` and ``bench``: what is registered, what a model looks at, what it
costs to run."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from convitac.cli.options import Commands, given_options, positive_int, share_float
from convitac.config import Config, preset_names
from convitac.errors import UserError


def cmd_list(args: argparse.Namespace, cfg: Config) -> int:
    from convitac import list_datasets, list_encoders, list_models

    what = {
        "models": list_models,
        "datasets": list_datasets,
        "encoders": list_encoders,
        "presets": preset_names,
    }[args.what]
    for name in what():
        print(name)
    return 0


def cmd_explain(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.explain.gradcam import require_gradcam

    require_gradcam()  # before any model or data is read
    from convitac.engine.checkpoint import load_model_and_spec
    from convitac.engine.saved import data_for_model, model_path
    from convitac.explain.report import explain, format_scores, label_of

    if (Path(args.model) / "study.json").is_file():  # a study: its cells over the seeds
        from convitac.explain.report import explain_study

        res = explain_study(
            args.model,
            [v for item in args.variants for v in item.split(",") if v],  # spaces or commas
            args.out,
            args.split,
            args.max_score,
            args.contact_radius,
            args.n,
        )
        print(res["files"][0].read_text())
        return 0
    paths = [Path(args.model)] + ([Path(args.compare)] if args.compare else [])
    loaded = [load_model_and_spec(model_path(p)) for p in paths]
    for p, (_, spec) in zip(paths, loaded, strict=True):
        if spec.get("task") is None:
            raise UserError(
                f"{p} is a self-supervised pretraining export with no classifier to explain: fit "
                "its probe with `convitac probe RUN` and explain RUN/probe-*/export"
            )
    tasks = {spec["task"] for _, spec in loaded}
    if len(tasks) > 1:
        raise UserError(f"--compare needs models of one task, got {sorted(tasks)}")
    if args.compare:
        check_comparable(paths[0], paths[1], loaded[0][1], loaded[1][1])
    task = tasks.pop()
    splits = data_for_model(
        model_path(paths[0]),
        cfg,
        task,
        args.split,
        given_options(args, "data", "synthetic"),
        bool(args.config),
        loaded[0][1],
    )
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
    for row in res.get("attention_mass") or []:
        print(
            f"CEC attention of {row['model']} over {row['n']} samples: vision keys "
            f"{row['attention_vision']:.3f}, touch keys {row['attention_touch']:.3f}"
        )
    print("wrote " + ", ".join(str(f) for f in res["files"]))
    return 0


# where data is stored or how it is made, not which data it is
_STORAGE_KEYS = {"data": ("cache", "num_workers"), "synthetic": ("cache", "workers")}


def data_identity(path: Path) -> dict[str, Any] | None:
    """Which data the run of ``path`` was trained on, from its ``config.yaml`` (``None`` where
    the export has no run beside it): the dataset, its root, and a synthetic world's settings."""
    from convitac.engine.saved import model_path, run_config

    saved = run_config(model_path(path))
    if not saved:
        return None
    data = dict(saved.get("data") or {})
    ident: dict[str, Any] = {"dataset": data.get("dataset")}
    if data.get("root"):
        ident["root"] = str(Path(str(data["root"])).expanduser().resolve())
    if data.get("dataset") == "synthetic":
        world = {k: v for k, v in (saved.get("synthetic") or {}).items()
                 if k not in _STORAGE_KEYS["synthetic"]}  # fmt: skip
        ident["synthetic"] = world
    return ident


def check_comparable(a: Path, b: Path, spec_a: dict[str, Any], spec_b: dict[str, Any]) -> None:
    """``explain --compare`` scores both models on ``a``'s data: refuse a model of another class
    list or another dataset (its scores there would mean nothing, and nothing would say so)."""
    names_a, names_b = spec_a.get("class_names"), spec_b.get("class_names")
    if names_a is not None and names_b is not None and list(names_a) != list(names_b):
        raise UserError(
            f"--compare {b}: its classes {list(names_b)} are not those of {a} "
            f"({list(names_a)}); both models are scored on {a}'s data, so they must share it"
        )
    ident_a, ident_b = data_identity(a), data_identity(b)
    if ident_a is not None and ident_b is not None and ident_a != ident_b:
        differ = sorted(k for k in {*ident_a, *ident_b} if ident_a.get(k) != ident_b.get(k))
        what = ", ".join(f"{k}: {ident_a.get(k)!r} against {ident_b.get(k)!r}" for k in differ
                         if k != "synthetic")  # fmt: skip
        if "synthetic" in differ:
            sa, sb = ident_a.get("synthetic") or {}, ident_b.get("synthetic") or {}
            keys = sorted(k for k in {*sa, *sb} if sa.get(k) != sb.get(k))
            what = ", ".join(filter(None, [what, *(f"synthetic.{k}: {sa.get(k)!r} against "
                                                   f"{sb.get(k)!r}" for k in keys)]))  # fmt: skip
        raise UserError(
            f"--compare {b} was trained on other data than {a} ({what}); both models are scored "
            f"on {a}'s data, so compare models of one dataset"
        )


def cmd_bench(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.deploy.bench import bench, format_bench, write_bench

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
        cec_frames=cfg.model.cec_frames,
        cec_image_size=cfg.model.cec_image_size,
    )
    k, size = cfg.model.cec_frames, cfg.model.cec_image_size
    setting = (
        f"E^c on {f'the last {k} frame(s)' if k else 'every frame'} "
        f"{f'at {size} px' if size else 'at full size'}"
    )
    print(
        f"{args.model} at {args.image_size} px, {args.frames}+{args.frames} frames, CEC: {setting} "
        f"(--model.cec_frames, --model.cec_image_size), median of {args.repeats} interleaved "
        f"repeats (warm-up excluded), on {args.device}:"
    )
    print(format_bench(rows))
    if args.out:
        print(f"wrote {write_bench(rows, args.out)}")
    return 0


def register_list(cmds: Commands) -> None:
    command = cmds.add
    p = command("list", "list registered models, datasets, encoders or presets", cmd_list)
    p.add_argument("what", choices=["models", "datasets", "encoders", "presets"])


def register(cmds: Commands) -> None:
    command = cmds.add
    p = command(
        "explain",
        "Grad-CAM per modality, CEC attention and PCA, scored against the true contact",
        cmd_explain,
        ("data", "synthetic"),
        None,
    )
    p.add_argument(
        "model", help="a run directory, best.ckpt, an export directory, or a study directory"
    )
    p.add_argument("--compare", default=None, help="a second model (e.g. the run without CEC)")
    p.add_argument(
        "--variants",
        nargs="+",
        default=["no_cec", "cec"],
        help="with a study directory: the variants whose cells are scored over its seeds, comma- "
        "or space-separated (as for `convitac study`)",
    )
    p.add_argument("--split", default="test", help="which split to explain and score")
    p.add_argument("--n", type=positive_int, default=16, help="samples in the pictures")
    p.add_argument(
        "--max-score", type=positive_int, default=None, help="score at most this many samples"
    )
    p.add_argument(
        "--contact-radius",
        type=share_float,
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
    p.add_argument(
        "--image-size", type=positive_int, default=None, help="frame side (default: 224)"
    )
    p.add_argument(
        "--frames", type=positive_int, default=None, help="frames per modality (default: 2)"
    )
    p.add_argument("--batch-size", type=positive_int, default=8, help="batch of the throughput run")
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="also write the rows to FILE.csv or FILE.json")
