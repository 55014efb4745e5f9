"""The docs stay true: the CLI reference is the parsers' own output, every shell block says
whether it runs, and the runnable ones run as printed, from a fresh directory."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md"]
FENCE = re.compile(r"(?:^(<!-- (runnable|long) -->)\n)?^```bash\n(.*?)^```", re.M | re.S)


def blocks(page: Path) -> list[tuple[str | None, str]]:
    return [(m.group(2), m.group(3)) for m in FENCE.finditer(page.read_text())]


def test_the_cli_reference_is_generated_from_the_parsers():
    from convitac.cli.reference import reference_markdown

    page = ROOT / "docs" / "reference" / "cli.md"
    assert page.read_text() == reference_markdown(), (
        "docs/reference/cli.md is stale: run `python -m convitac.cli.reference docs/reference/cli.md`"
    )


def test_every_shell_block_says_whether_it_runs():
    unmarked = [
        f"{p.relative_to(ROOT)}: {code.splitlines()[0] if code else ''}"
        for p in PAGES
        for mark, code in blocks(p)
        if mark is None
    ]
    assert not unmarked, f"bash blocks need <!-- runnable --> or <!-- long --> above: {unmarked}"


RUNNABLE = [
    pytest.param(code, id=f"{p.relative_to(ROOT)}:{i}")
    for p in PAGES
    for i, (mark, code) in enumerate(blocks(p))
    if mark == "runnable"
]


@pytest.mark.parametrize("code", RUNNABLE)
def test_a_runnable_block_runs_as_printed(code, tmp_path):
    (tmp_path / "tests").symlink_to(ROOT / "tests")  # fixtures the blocks name
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "HF_HUB_OFFLINE": "1",
    }
    res = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, (
        f"{code}\n--- stdout\n{res.stdout[-2000:]}\n--- stderr\n{res.stderr[-3000:]}"
    )
