"""The demo's headline claim, checked end to end (slow: about 100 s on 2 cores; `make test-all`)."""

import csv

import pytest

from convitac.config import build_config
from convitac.engine.demo import run_demo


@pytest.mark.slow
def test_cec_is_ahead_on_the_demo_material_task(tmp_path):
    cfg = build_config("demo", {"run.progress": "false"})
    assert run_demo(cfg, tmp_path, tasks=("material",)) == 0
    with (tmp_path / "results.csv").open() as fh:
        row = next(csv.DictReader(fh))
    assert float(row["acc_cec"]) > float(row["acc_no_cec"]) + 0.05, row
    assert float(row["acc_no_cec"]) > float(row["chance"]) + 0.2, row  # the baseline learns too
