"""The ``convitac`` command line: parse, build a config, call the engine, data or viz code.

Every command that runs from a config takes ``--config PRESET_OR_YAML`` and one option per config
key (``--model.fusion sws``), listed with its default under ``--help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from convitac.config import DEMO_QUICK, Config, build_config, iter_fields, override, preset_names
from convitac.errors import UserError

Handler = Callable[[argparse.Namespace, Config], int]


def _type_name(tp: Any) -> str:
    return str(tp).replace("typing.", "").replace("<class '", "").replace("'>", "")


def add_config_args(
    parser: argparse.ArgumentParser,
    sections: Sequence[str],
    preset: str | None,
    shown: tuple[str, Config] | None = None,
) -> None:
    """Add ``--config`` and one ``--section.key VALUE`` option per config field of ``sections``.

    ``shown`` is ``(name, config)`` of a ``--config`` given with ``--help``: the help then lists
    that config's values instead of the base defaults.
    """
    parser.add_argument(
        "--config",
        default=preset,
        help=f"preset name ({', '.join(preset_names())}) or YAML path",
    )
    groups: dict[str, argparse._ArgumentGroup] = {}
    source = f", from --config {shown[0]}" if shown else ""
    for key, tp, default, note in iter_fields(shown[1] if shown else Config()):
        section = key.split(".")[0]
        if section not in sections:
            continue
        if section not in groups:
            groups[section] = parser.add_argument_group(f"{section} options")
        groups[section].add_argument(
            f"--{key}",
            dest=key,
            default=argparse.SUPPRESS,
            metavar=_type_name(tp).upper().replace(" | NONE", "?"),
            help=f"{note} (default: {default}{source})".replace("%", "%%").strip(),
        )


def _help_config(argv: Sequence[str]) -> tuple[str, Config] | None:
    """With ``--help``, the config that ``--config NAME`` names (to show its values)."""
    if not ({"-h", "--help"} & set(argv)):
        return None
    for i, a in enumerate(argv):
        name = a.partition("=")[2] if a.startswith("--config=") else None
        if a == "--config" and i + 1 < len(argv):
            name = argv[i + 1]
        if name:
            try:
                return name, build_config(name, {})
            except UserError:
                return None  # the command itself then reports the bad --config
    return None


def config_from_args(args: argparse.Namespace, extra: Sequence[str]) -> Config:
    """Preset, then the ``--section.key`` options given, then unknown ``--a.b`` ones (an error)."""
    overrides = {k: v for k, v in vars(args).items() if "." in k}
    cfg = build_config(getattr(args, "config", None), overrides)
    it = iter(extra)
    sections = getattr(args, "sections", None)
    for token in it:
        if token.startswith("--") and "." in token:
            key, _, value = token[2:].partition("=")
            section = key.split(".")[0]
            if sections is not None and section in {f.name for f in dataclasses.fields(cfg)}:
                if section not in sections:
                    name = " ".join(
                        x for x in (args.command, getattr(args, "data_command", None)) if x
                    )
                    raise UserError(
                        f"--{key} does not apply to `convitac {name}`"
                        + (
                            f" (its options: {', '.join(f'--{s}.*' for s in sections)})"
                            if sections
                            else " (it takes no config options)"
                        )
                    )
            override(cfg, key, value if value else next(it, ""))  # raises: names valid keys
        else:
            raise UserError(f"unrecognised argument {token!r}")
    return cfg


# ----------------------------------------------------------------------------------------------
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


def cmd_data_synth(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import world_from_config
    from convitac.data.folder import MANIFEST, write_folder

    if (Path(args.out) / MANIFEST).exists() and not args.overwrite:
        raise UserError(
            f"{Path(args.out) / MANIFEST} exists: refusing to overwrite a dataset (pass --overwrite, "
            "or choose another --out)"
        )

    world = world_from_config(cfg.data, cfg.synthetic)
    print(world.summary())
    ds = world.generate(cfg.synthetic.num_samples)
    splits = world.split_indices(ds)
    manifest = write_folder(ds, args.out, splits, {"material": list(world.materials.names)})
    counts = ", ".join(f"{k} {len(v)}" for k, v in splits.items())
    print(f"wrote {len(ds)} samples ({counts}) to {manifest}")
    if args.videos:
        from convitac.data.folder import write_videos

        files = write_videos(ds, args.out, splits.get(args.video_split, splits[next(iter(splits))]))
        print(f"wrote {', '.join(str(f) for f in files)}")
    return 0


def cmd_data_limits(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import world_from_config

    world = world_from_config(cfg.data, cfg.synthetic)
    lim = world.limits(args.scenes, seed=args.seed)
    print(
        f"Best achievable accuracy on held-out objects ({args.scenes} Monte-Carlo scenes, "
        f"{world.num_materials} materials, {world.distractors} distractors, "
        f"confuser_prob {world.confuser_prob}):"
    )
    print("| task | vision only | touch only | both | +/- |\n|---|---|---|---|---|")
    for task, row in lim.items():
        print(
            f"| {task} | {row['vision']:.4f} | {row['touch']:.4f} | {row['both']:.4f} | "
            f"{row['error']:.4f} |"
        )
    print("| grasp | n/a | n/a | n/a | depends on continuous press depth and size |")
    return 0


def cmd_data_show(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import FolderDataset, world_from_config
    from convitac.viz.contact_sheet import contact_sheet

    names = None
    if args.source == "synthetic":
        world = world_from_config(cfg.data, cfg.synthetic)
        ds: Any = world.generate(max(args.num, 1))
        names = world.materials.names
    else:
        ds = FolderDataset(args.source, image_size=None)
    path = contact_sheet(ds, args.out, num_samples=args.num, material_names=names)
    print(f"wrote {path}")
    return 0


def cmd_demo(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.engine.demo import run_demo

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


# ----------------------------------------------------------------------------------------------
def build_parser(shown: tuple[str, Config] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convitac",
        allow_abbrev=False,  # --train.epoch must not silently mean --train.epochs
        description="Visual-tactile representation learning: ConViTac, baselines and datasets.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    fmt = argparse.ArgumentDefaultsHelpFormatter

    def command(
        name: str,
        help: str,
        handler: Handler,
        sections: Sequence[str] = (),
        preset: str | None = None,
        parent: Any = sub,
    ) -> argparse.ArgumentParser:
        p = parent.add_parser(
            name, help=help, description=help, formatter_class=fmt, allow_abbrev=False
        )
        if sections:
            if shown is None and preset is not None:  # the command's own preset, e.g. demo
                add_config_args(p, sections, preset, (preset, build_config(preset, {})))
            else:
                add_config_args(p, sections, preset, shown)
        if "data" in sections:
            p.add_argument(
                "--skip-missing",
                action="store_true",
                help="skip and count bad samples (same as --data.skip_missing true)",
            )
        if "run" in sections:
            for flag in ("accelerator", "devices", "precision"):
                p.add_argument(
                    f"--{flag}",
                    dest=f"run.{flag}",
                    default=argparse.SUPPRESS,
                    help=f"same as --run.{flag}",
                )
        p.set_defaults(handler=handler, sections=tuple(sections))
        return p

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

    p = command("list", "list registered models, datasets, encoders or presets", cmd_list)
    p.add_argument("what", choices=["models", "datasets", "encoders", "presets"])

    data = sub.add_parser(
        "data",
        help="make, look at, prepare and verify datasets",
        formatter_class=fmt,
        allow_abbrev=False,
    )
    dsub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)
    p = command(
        "synth",
        "write the synthetic world in the folder format (manifest.csv + PNG)",
        cmd_data_synth,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--videos",
        action="store_true",
        help="also write one split as vision.mp4 + touch.mp4 with per-frame labels (frames.csv)",
    )
    p.add_argument("--video-split", default="test", help="the split the videos show")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already at --out")
    p = command(
        "limits",
        "best achievable accuracy per task from vision only, touch only and both (synthetic world)",
        cmd_data_limits,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument("--scenes", type=int, default=1_000_000, help="Monte-Carlo scene draws")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte-Carlo draws")
    p = command(
        "show",
        "write a contact sheet PNG of samples",
        cmd_data_show,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument("source", help="a folder-format directory, or 'synthetic'")
    p.add_argument("--out", default="sheet.png", help="PNG path")
    p.add_argument("--num", type=int, default=8, help="number of samples (rows)")

    _add_engine_commands(sub, command, dsub)
    return parser


def _add_engine_commands(
    sub: Any, command: Callable[..., argparse.ArgumentParser], dsub: Any
) -> None:
    """Training, evaluation, export and real-dataset commands (see convitac.engine, convitac.data)."""
    from convitac import cli_engine

    cli_engine.register(sub, command, dsub)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. A :class:`~convitac.errors.UserError` is one line on stderr and exit code
    2; a full disk or a permission problem is one line and exit code 1; anything else is a bug and
    keeps its traceback. ``--debug`` (anywhere on the line) shows the traceback in every case."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser(_help_config(argv))
    args, extra = parser.parse_known_args(argv)
    if args.version:
        from convitac import __version__

        print(__version__)
        return 0
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        cfg = config_from_args(args, extra)
        if getattr(args, "skip_missing", False):
            cfg.data.skip_missing = True
        return int(args.handler(args, cfg) or 0)
    except UserError as e:
        if debug:
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.errno not in ENVIRONMENT_ERRNOS:
            raise
        if debug:
            traceback.print_exc()
        text = e.strerror or str(e)
        where = f" ({e.filename})" if e.filename and str(e.filename) not in text else ""
        print(f"error: {text}{where}", file=sys.stderr)
        return 1


# Errors of the machine rather than of convitac: a message, not a traceback.
ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EACCES, errno.EROFS, errno.EDQUOT, errno.EPERM}


if __name__ == "__main__":
    raise SystemExit(main())
