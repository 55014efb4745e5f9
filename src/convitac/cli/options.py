"""Options every command shares: ``--config`` and one ``--section.key`` option per config field,
the short device flags, and the factory that adds a subcommand with them."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from convitac.config import Config, build_config, iter_fields, override, preset_names, validate
from convitac.errors import UserError

Handler = Callable[[argparse.Namespace, Config], int]
# Every section of the config: what the training commands take.
ALL = ("data", "synthetic", "model", "contrastive", "train", "run")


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


def help_config(argv: Sequence[str]) -> tuple[str, Config] | None:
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
    return validate(cfg)


def int_in(low: int, high: int | None = None, what: str = "an integer") -> Any:
    """An argparse type: an integer in ``[low, high]`` (else a usage error naming the value)."""
    want = f"{what} >= {low}" if high is None else f"{what} from {low} to {high}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {want}, got {value}")
        return value

    parse.__name__ = f"int_in_{low}_{high}"
    return parse


positive_int = int_in(1)  # counts of one or more: epochs, trials, samples
count_int = int_in(0)  # counts that may be 0: rows shown
seed_int = int_in(0, 2**32 - 1, "a seed: an integer")  # numpy's and Fabric's range


def share_float(text: str) -> float:
    """An argparse type: a finite share in (0, 1] (else a usage error naming the value)."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= 1):
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text}")
    return value


SLURM_OPTIONS: dict[str, tuple[Any, str]] = {
    "partition": (str, "SLURM partition"),
    "account": (str, "SLURM account"),
    "qos": (str, "SLURM quality of service"),
    "gpus_per_node": (positive_int, "GPUs per job"),
    "cpus_per_task": (positive_int, "CPU cores per job"),
    "mem_gb": (positive_int, "memory per job, GB"),
    "timeout_min": (positive_int, "wall-clock limit per job, minutes"),
}


def add_launch_args(p: argparse.ArgumentParser) -> None:
    """``--launcher``, ``--jobs``, ``--cluster`` and the ``--slurm.*`` job settings."""
    g = p.add_argument_group("launch options")
    g.add_argument(
        "--launcher",
        choices=["local", "submitit"],
        default="local",
        help="local processes, or one submitit job per cell (SLURM, or submitit's local/debug "
        "executors)",
    )
    g.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="local worker processes (each gets its share of the threads)",
    )
    g.add_argument(
        "--cluster",
        choices=["slurm", "local", "debug"],
        default=None,
        help="submitit executor: slurm, local or debug (default: slurm where sbatch exists)",
    )
    g.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="CPU threads per job (default: the machine's cores divided by --jobs; fixed, it "
        "makes results bitwise identical across launchers)",
    )
    for name, (tp, text) in SLURM_OPTIONS.items():
        g.add_argument(f"--slurm.{name}", dest=f"slurm_{name}", type=tp, default=None, help=text)


def launch_from_args(args: argparse.Namespace) -> Any:
    from convitac.experiments.launch import Launch

    slurm = {k: getattr(args, f"slurm_{k}") for k in SLURM_OPTIONS}
    return Launch(args.launcher, args.jobs, args.cluster, slurm, args.threads)


def command_line() -> str | None:
    """The command as typed (for the reports that print it beside their numbers)."""
    import shlex
    import sys

    return "convitac " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None


def given_options(args: argparse.Namespace, *sections: str) -> dict[str, Any]:
    """The dotted ``--section.key`` values given on the command line for ``sections``."""
    return {k: v for k, v in vars(args).items() if k.split(".")[0] in sections and "." in k}


class Commands:
    """Adds subcommands that share the config options, ``--skip-missing`` and the device flags.

    ``shown`` is ``(name, config)`` of a ``--config`` given with ``--help`` (its values are shown).
    """

    def __init__(self, sub: Any, shown: tuple[str, Config] | None) -> None:
        self.sub, self.shown = sub, shown
        self.fmt = argparse.ArgumentDefaultsHelpFormatter

    def add(
        self,
        name: str,
        help: str,
        handler: Handler,
        sections: Sequence[str] = (),
        preset: str | None = None,
        parent: Any = None,
    ) -> argparse.ArgumentParser:
        p = (parent or self.sub).add_parser(
            name, help=help, description=help, formatter_class=self.fmt, allow_abbrev=False
        )
        if sections:
            if self.shown is None and preset is not None:  # the command's own preset, e.g. demo
                add_config_args(p, sections, preset, (preset, build_config(preset, {})))
            else:
                add_config_args(p, sections, preset, self.shown)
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


# Which commands' --out is one file (the others write a directory there).
FILE_OUTPUTS = ("cmd_eval", "cmd_predict", "cmd_data_show", "cmd_bench")
# Commands that write run directories under run.out_dir even when it is not given.
RUN_WRITERS = ("cmd_pretrain", "cmd_train", "cmd_demo")


def check_output_paths(args: argparse.Namespace, cfg: Config) -> None:
    """One policy for every command that writes: before any work, an output location that is a
    file where a directory is meant (or a directory where a file is meant), or that lies beneath
    a file, is refused with the path and the reason. Caches are outputs too."""
    handler = getattr(getattr(args, "handler", None), "__name__", "")
    wanted: list[tuple[str, str | None, bool]] = []  # (option, path, is a directory)
    out = getattr(args, "out", None)
    if out:
        wanted.append(("--out", out, handler not in FILE_OUTPUTS))
    video = getattr(args, "video", None)
    if isinstance(video, str) and video:  # predict --live --video OUT.mp4
        wanted.append(("--video", video, False))
    if getattr(args, "run.out_dir", None) is not None or handler in RUN_WRITERS:
        wanted.append(("--run.out_dir", cfg.run.out_dir, True))
    for option, value in (("--synthetic.cache", cfg.synthetic.cache),):
        if value:
            wanted.append((option, value, True))
    for option, value, is_dir in wanted:
        path = Path(str(value))
        for parent in path.parents:
            if parent.exists() and not parent.is_dir():
                raise UserError(f"{option} {path}: {parent} is a file, not a directory")
        if is_dir and path.exists() and not path.is_dir():
            raise UserError(f"{option} {path}: is a file; expected a directory to write into")
        if not is_dir and path.is_dir():
            raise UserError(f"{option} {path}: is a directory; expected a file path")


def available_cpus() -> int:
    """The cores this process may run on (its CPU affinity, e.g. under taskset or a cgroup's
    cpuset), not the machine's count."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def apply_threads(cfg: Config) -> int | None:
    """torch's CPU threads for this command: ``--run.threads N``; else ``OMP_NUM_THREADS`` as
    set (left to torch); else the cores this process may use. Returns the count set, if any."""
    import os

    if cfg.run.threads is None and os.environ.get("OMP_NUM_THREADS"):
        return None
    n = cfg.run.threads or available_cpus()
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
