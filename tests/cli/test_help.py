"""The ``--help`` of every command, against a committed snapshot.

The snapshot proves that moving code between modules changes no option, default or help text.
A deliberate change to the command line regenerates it:
``CONVITAC_UPDATE_HELP=1 python -m pytest tests/cli/test_help.py``, and the diff is reviewed.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import pytest

from convitac.cli import build_parser, main

SNAPSHOT = Path(__file__).with_name("help_snapshot.json")


def _commands(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> list[tuple[str, ...]]:
    out = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _commands(sub, (*prefix, name))
    return out


def help_texts(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> dict[str, str]:
    monkeypatch.setenv("COLUMNS", "100")  # argparse wraps to the terminal width
    texts = {}
    for cmd in _commands(build_parser()):
        with pytest.raises(SystemExit):
            main([*cmd, "--help"])
        texts[" ".join(cmd) or "(top)"] = capsys.readouterr().out
    return texts


def test_help_of_every_command_is_unchanged(monkeypatch, capsys):
    texts = help_texts(monkeypatch, capsys)
    if os.environ.get("CONVITAC_UPDATE_HELP"):
        SNAPSHOT.write_text(json.dumps(texts, indent=1, sort_keys=True) + "\n")
    want = json.loads(SNAPSHOT.read_text())
    assert sorted(texts) == sorted(want), "commands added or removed"
    for cmd, text in want.items():
        assert texts[cmd] == text, f"`convitac {cmd} --help` changed"


def test_study_help_names_every_built_in_variant(monkeypatch, capsys):
    from convitac.experiments.study import VARIANTS

    monkeypatch.setenv("COLUMNS", "1000")  # one line per option, no wrapping to split a name
    with pytest.raises(SystemExit):
        main(["study", "--help"])
    line = next(s for s in capsys.readouterr().out.splitlines() if "built-in variants" in s)
    listed = line.split("comma- or space-separated:")[1].split("(default")[0]
    assert sorted(v.strip() for v in listed.split(",")) == sorted(VARIANTS)
