"""The ``convitac`` command line: parse, build a config, call the library.

Every command that runs from a config takes ``--config PRESET_OR_YAML`` and one option per config
key (``--model.fusion sws``), listed with its default under ``--help``. One module per command
group, each only parsing and calling the library: :mod:`~convitac.cli.train` (pretrain, train,
eval), :mod:`~convitac.cli.data` (data synth, limits, show, prepare, verify),
:mod:`~convitac.cli.experiments` (demo, study, tables, probe), :mod:`~convitac.cli.inspect`
(list, explain, bench) and :mod:`~convitac.cli.predict` (export, predict); the shared options are
in :mod:`~convitac.cli.options`.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
import traceback
from collections.abc import Sequence

from convitac.cli import data, experiments, inspect, predict, train
from convitac.cli.options import (
    Commands,
    apply_threads,
    check_output_paths,
    config_from_args,
    help_config,
)
from convitac.config import Config
from convitac.errors import UserError


def build_parser(shown: tuple[str, Config] | None = None) -> argparse.ArgumentParser:
    """The whole parser; ``shown`` is a ``--config`` given with ``--help`` (its values are shown)."""
    parser = argparse.ArgumentParser(
        prog="convitac",
        allow_abbrev=False,  # --train.epoch must not silently mean --train.epochs
        description="Visual-tactile representation learning: ConViTac, baselines and datasets.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of any error (also accepted anywhere on the line)",
    )
    cmds = Commands(parser.add_subparsers(dest="command", metavar="COMMAND"), shown)
    # The order of `convitac --help`.
    experiments.register_demo(cmds)
    inspect.register_list(cmds)
    data.register(cmds)
    train.register(cmds)
    experiments.register(cmds)
    inspect.register(cmds)
    predict.register(cmds)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. A :class:`~convitac.errors.UserError` is one line on stderr and exit code
    2; a full disk or a permission problem is one line and exit code 1; anything else is a bug and
    keeps its traceback. ``--debug`` (anywhere on the line) shows the traceback in every case."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser(help_config(argv))
    args, extra = parser.parse_known_args(argv)
    if args.version:
        from convitac.version import __version__

        print(__version__)
        return 0
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        cfg = config_from_args(args, extra)
        if getattr(args, "skip_missing", False):
            cfg.data.skip_missing = True
        check_output_paths(args, cfg)
        if "run" in getattr(args, "sections", ()):
            apply_threads(cfg)
        return int(args.handler(args, cfg) or 0)
    except UserError as e:
        if debug:
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `convitac eval ... | head`: the reader left; files are written
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 141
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

__all__ = ["build_parser", "main"]
