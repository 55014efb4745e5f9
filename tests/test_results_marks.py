"""Committed tables and studies mark the cells that did not train (best val epoch in the first
tenth of the run, :func:`convitac.experiments.stats.not_trained`): a folder whose Markdown predates
the mark would show them as results without a word."""

from __future__ import annotations

import re
from pathlib import Path

from convitac.experiments.results import read_rows
from convitac.experiments.stats import not_trained

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
SAID = re.compile(r"\*\*(\d+) of (\d+) cells did not train\*\*")


def untrained(csv: Path) -> tuple[int, int]:
    rows = [r for r in read_rows(csv) if r.get("best_epoch") is not None]
    return sum(not_trained(r["best_epoch"], r["epochs_run"]) for r in rows), len(rows)


def said(md: Path) -> tuple[int, int]:
    counts = [(int(a), int(b)) for a, b in SAID.findall(md.read_text(encoding="utf-8"))]
    return sum(a for a, _ in counts), sum(b for _, b in counts)


def test_every_committed_cell_that_did_not_train_is_counted_in_its_markdown():
    """A table says "**n of N cells did not train**" once, over all its cells; a study once per
    data point that has any, so its counts add up to the study's."""
    tables = [(c, c.with_suffix(".md")) for c in RESULTS.glob("*/table_*.csv")]
    studies = [(c, c.with_name("results.md")) for c in RESULTS.glob("*/results.csv")]
    assert len(tables) > 15 and len(studies) > 8
    wrong = {}
    for csv, md in tables + studies:
        bad, cells = untrained(csv)
        got, of = said(md)
        if got != bad or (bad and (csv, md) in tables and of != cells):
            wrong[csv.relative_to(RESULTS).as_posix()] = {"csv": (bad, cells), "md": (got, of)}
    assert not wrong, wrong


def test_a_table_row_named_none_is_read_as_its_name():
    """Table IV's row without conditioning is called None: read back as a name, not a value left
    out (its cells were counted under no row)."""
    rows = read_rows(RESULTS / "tables-sim-grasp" / "table_4.csv")
    assert sum(r["row"] == "None" for r in rows) == 3


def test_a_marked_table_marks_each_cell_and_lists_its_epochs():
    md = (RESULTS / "tables-sim-grasp" / "table_3.md").read_text(encoding="utf-8")
    assert "| DINO | 52.1 ± 3.3 †2/3 | 84.3 |" in md  # 2 of its 3 seeds peaked in epoch 1 of 6
    assert "| DINO | 1/6 †, 1/6 †, 2/7 |" in md
