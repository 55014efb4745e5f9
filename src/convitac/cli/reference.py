"""The command-line reference of the docs, generated from the parsers so it cannot drift.

``python -m convitac.cli.reference docs/reference/cli.md`` (``make docs`` runs it) writes one
section per command with its ``--help``; a test fails when the committed page differs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from convitac.cli import build_parser

WIDTH = "100"  # argparse wraps help to the terminal width; the page is generated at a fixed one


def commands(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every command and sub-command with its parser, in the order of ``--help``."""
    out = [(prefix, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += commands(sub, (*prefix, name))
    return out


def reference_markdown() -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        parts = [
            "# Command-line reference",
            "",
            "Generated from the parsers by `python -m convitac.cli.reference` (`make docs`); "
            "every option of a command that runs from a config is a config key "
            "(`--section.key VALUE`, see the [configuration](../training.md#configuration)).",
            "",
        ]
        for cmd, parser in commands(build_parser()):
            title = " ".join(("convitac", *cmd))
            parts += [f"## `{title}`", "", "```text", parser.format_help().rstrip(), "```", ""]
        return "\n".join(parts)
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    text = reference_markdown()
    if out is None:
        print(text)
    else:
        out.write_text(text)
        print(f"wrote {out}")
