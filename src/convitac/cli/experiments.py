"""``convitac demo``, ``study``, ``tables`` and ``probe``: experiments that train and compare models."""

from __future__ import annotations

import argparse
from pathlib import Path

from convitac.cli.options import (
    ALL,
    Commands,
    add_launch_args,
    command_line,
    given_options,
    launch_from_args,
    positive_int,
    seed_int,
)
from convitac.config import DEMO_QUICK, Config
from convitac.errors import UserError


def cmd_demo(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.experiments.demo import run_demo

    given = getattr(args, "run.out_dir", None)
    if given and args.out and Path(given) != Path(args.out):
        raise UserError(
            f"--out {args.out} and --run.out_dir {given} disagree: the demo writes everything "
            "under one directory (give one of them)"
        )
    if getattr(args, "run.name", None):
        raise UserError(
            "--run.name does not apply to `convitac demo`: it names its runs itself (pretrain, "
            "train-TASK-cec, train-TASK-no_cec) inside --out"
        )
    out = Path(args.out or given or "runs/demo")
    return run_demo(cfg, out_dir=out, quick=args.quick, tasks=tuple(args.tasks))


def cmd_study(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.experiments.launch import refuse_distributed_cells

    refuse_distributed_cells(cfg, "study")
    from convitac.experiments.study import run_study

    variants = [v for item in args.variants for v in item.split(",") if v] + list(args.variant)
    per_variant = None
    given = list(args.tuned or [])
    one = Path(given[0]) if len(given) == 1 else None
    if len(given) > 1:
        alone = [g for g in given if Path(g).is_file() or (Path(g) / "best.json").exists()]
        if alone:
            raise UserError(
                f"--tuned {alone[0]}: one space's folder or best.json applies alone, to every "
                "variant; to give several, name `convitac tune --out` folders"
            )
    if len(given) > 1 or (one is not None and one.is_dir() and not (one / "best.json").exists()):
        per_variant = given  # `tune --out` folders: each variant takes its family's space
    elif one is not None:
        from convitac.experiments.tuned import apply, read_best

        info = read_best(one)
        apply(cfg, info["overrides"])
        print(
            f"--tuned {one}: {info['space']}'s best of {info['finished_trials']} trials "
            f"(val {info['value']:.3f}): "
            + ", ".join(f"{k} {v}" for k, v in sorted(info["overrides"].items()))
        )
    res = run_study(
        cfg,
        variants,
        args.seeds,
        args.out,
        args.reference,
        cfg.run.progress,
        args.label_fractions,
        launch_from_args(args),
        command_line(),
        [h for item in args.hypotheses for h in item.split(",") if h] if args.hypotheses else None,
        args.data_sizes,
        per_variant,
    )
    print(res["files"]["md"].read_text())
    print("files: " + ", ".join(str(f) for f in res["files"].values()))
    return 0


def cmd_probe(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.probe import probe
    from convitac.engine.saved import use_saved_data

    # the data the baseline was pretrained on, unless --config or --data.* name other data
    given = given_options(args, "data", "synthetic")
    use_saved_data(cfg, Path(args.run), given, bool(args.config), required=False)
    res = probe(cfg, args.run)
    print(f"probe directory: {res['run_dir']}")
    return 0


def cmd_tables(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.experiments.launch import refuse_distributed_cells

    refuse_distributed_cells(cfg, "tables")
    from convitac.experiments.tables import TABLE_IDS, run_tables

    tables: list[int | str] = []
    for t in args.table:
        tables += list(TABLE_IDS) if t == "all" else [int(t) if t.isdigit() else t]
    overrides = {k: v for k, v in vars(args).items() if "." in k}
    res = run_tables(
        tables,
        args.data,
        args.seeds,
        args.budget,
        args.out,
        overrides,
        cfg.run.progress,
        command_line(),
        launch_from_args(args),
        args.tasks,
        args.config,
        args.tuned,
    )
    for tid, f in res["files"].items():
        if tid != "readme":
            print(f["md"].read_text())
    print(f"tables written to {args.out} in {res['wall_s']:.0f} s (see {res['files']['readme']})")
    return 0


def cmd_tune(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.experiments.launch import refuse_distributed_cells

    refuse_distributed_cells(cfg, "tune")
    from convitac.experiments.tune import run_tune

    overrides = {k: v for k, v in vars(args).items() if "." in k}
    spaces = [x for item in args.space for x in item.split(",") if x]
    res = run_tune(
        spaces,
        args.data,
        args.seeds,
        args.budget,
        args.out,
        args.trials,
        overrides,
        args.config,
        launch_from_args(args),
        args.storage,
        args.pruner,
        args.sampler_seed,
        command_line(),
        args.startup_trials,
        args.prune_after,
    )
    for name, info in res.items():
        print(
            f"{name}: best val {info['value']:.4f} (trial {info['trial']} of "
            f"{info['finished_trials']} finished; {info['trial_s']:.0f} s of trials): "
            + ", ".join(f"{k} {v}" for k, v in sorted(info["overrides"].items()))
        )
        print(f"  {Path(args.out) / name / 'best.yaml'} (train --config), best.json (--tuned)")
    return 0


def register_demo(cmds: Commands) -> None:
    command = cmds.add
    p = command(
        "demo",
        "the whole method on the synthetic world: pretrain, train with and without CEC, evaluate",
        cmd_demo,
        ("data", "synthetic", "model", "contrastive", "train", "run"),
        "demo",
    )
    p.add_argument(
        "--out",
        default=None,
        help="demo output directory (same as --run.out_dir; default runs/demo)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a smoke test in seconds, not a result: "
        + ", ".join(f"{k} {v}" for k, v in DEMO_QUICK.items()),
    )
    p.add_argument(
        "--tasks",
        nargs="+",
        default=["material", "grasp"],
        help="tasks to train (material, hardness, roughness, grasp)",
    )


def register(cmds: Commands) -> None:
    command = cmds.add
    p = command(
        "study",
        "variants x seeds: train each variant on each seed's world, select on val, test once, "
        "compare in pairs (results.csv, results.md, study.png; resumable)",
        cmd_study,
        ALL,
        "study",
    )
    p.add_argument(
        "--variants",
        nargs="+",
        default=["no_cec,learned,random_frozen,cec"],
        help="built-in variants, comma- or space-separated: no_cec, learned, random_frozen, cec, "
        "cec_cheap, cec_full, cec_residual, cec_per_modality_proj, cec_stage1_aug",
    )
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="a custom variant NAME:section.key=value,... (repeatable)",
    )
    p.add_argument("--seeds", nargs="+", type=seed_int, default=[0, 1, 2, 3, 4], help="seeds")
    p.add_argument(
        "--reference",
        default=None,
        help="variant the others are paired against (default: the first)",
    )
    p.add_argument(
        "--hypotheses",
        nargs="+",
        default=None,
        help="the claims tested, A-B each (comma- or space-separated), Holm-corrected as one "
        "family; default: cec-no_cec, cec-learned, cec-random_frozen and cec_cheap-cec where "
        "both are variants (none of those: every variant against the reference)",
    )
    p.add_argument("--out", required=True, help="study directory (a rerun skips finished cells)")
    p.add_argument(
        "--label-fractions",
        nargs="+",
        type=float,
        default=None,
        help="labelled shares of the training objects for Stage 2 (label efficiency), e.g. "
        "0.02 0.05 0.1 0.25 1; Stage 1 always sees every training pair (default: "
        "train.label_fraction's one value)",
    )
    p.add_argument(
        "--data-sizes",
        nargs="+",
        type=int,
        default=None,
        help="data scaling (synthetic worlds): synthetic.num_samples per point, e.g. 800 1600 3200 "
        "6400, num_objects scaled alike; every split and Stage 1 grow with it",
    )
    p.add_argument(
        "--tuned",
        nargs="+",
        action="extend",
        default=None,
        help="`convitac tune --out` folders, one per searched task if you like (each variant "
        "takes the space of its family that fits it, searched on the study's task where one "
        "was, as a row of `tables --tuned` does), or one space's folder (OUT/SPACE) or "
        "best.json: its tuned overrides on top of the config, for every variant",
    )
    add_launch_args(p)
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
    p.add_argument("--seeds", nargs="+", type=seed_int, default=[0, 1, 2], help="seeds")
    p.add_argument("--budget", default="smoke", help="smoke | demo | paper")
    p.add_argument(
        "--tasks",
        nargs="+",
        default=None,
        help="only the columns of these tasks (material, hardness, roughness, grasp); default "
        "every column. A later run into the same --out reuses the finished cells",
    )
    p.add_argument("--out", required=True, help="output directory (a rerun skips finished cells)")
    p.add_argument(
        "--tuned",
        nargs="+",
        action="extend",
        default=None,
        help="`convitac tune --out` folders (one per searched task, e.g. a material and a grasp "
        "search): each cell takes the tuned overrides of the space of its row's family that "
        "fits it, searched on its column's task where one was (equal trials required); "
        "README.md lists which, and the cells that took another task's search",
    )
    add_launch_args(p)
    p = command(
        "tune",
        "search hyperparameters on val with Optuna (seeded TPE, a pruner), the same number of "
        "trials for every search space; best.yaml / best.json per space (resumable, shareable)",
        cmd_tune,
        (*ALL, "probe"),
        None,
    )
    p.add_argument(
        "--space",
        nargs="+",
        required=True,
        help="search spaces: names in convitac/configs/tune (convitac, convitac_no_cec, vtfsa, "
        "stam, calandra, mvitac, ...) or YAML paths, comma- or space-separated",
    )
    p.add_argument(
        "--data", default="synthetic", help="the dataset of the cells, as for `convitac tables`"
    )
    p.add_argument("--budget", default="demo", help="the tables budget the trials start from")
    p.add_argument(
        "--seeds",
        nargs="+",
        type=seed_int,
        default=[0],
        help="seeds of each trial; the objective is their mean val accuracy (test is never read)",
    )
    p.add_argument(
        "--trials",
        type=positive_int,
        default=16,
        help="finished (complete or pruned) trials per space: the equal budget",
    )
    p.add_argument(
        "--pruner",
        default="median",
        help="median | hyperband | none: fed each epoch's val accuracy",
    )
    p.add_argument(
        "--prune-after",
        type=int,
        default=None,
        help="epochs every trial trains before the pruner may stop it (default 10: the first "
        "epochs of a ViT are noise around chance)",
    )
    p.add_argument("--sampler-seed", type=seed_int, default=0, help="the TPE sampler's seed")
    p.add_argument(
        "--startup-trials",
        type=positive_int,
        default=None,
        help="random trials before TPE models the results (default: half of --trials, "
        "at least 4, at most 10)",
    )
    p.add_argument(
        "--storage",
        default=None,
        help="Optuna storage: an RDB URL (default sqlite:///OUT/tune.db; postgresql://..., "
        "mysql://...) or journal:PATH (a journal file on a shared filesystem)",
    )
    p.add_argument("--out", required=True, help="output directory (a rerun resumes its studies)")
    add_launch_args(p)
