"""The results store: concurrent workers compute every cell once and lose none; a kill leaves it
readable and the killed cell is computed again; damaged files are reported, not fatal."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from convitac.experiments.store import ResultStore

ROOT = Path(__file__).resolve().parents[2]


def _worker(out, n, seed, *extra):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.experiments.store_worker",
            str(out),
            str(n),
            str(seed),
            *extra,
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )


def test_concurrent_workers_compute_every_cell_exactly_once(tmp_path):
    n = 60
    procs = [_worker(tmp_path, n, seed) for seed in range(4)]
    for p in procs:
        assert p.wait(timeout=120) == 0
    store = ResultStore(tmp_path)
    rows = store.rows()
    assert sorted(rows) == [f"k{i:03d}" for i in range(n)]  # none lost
    assert all(rows[k]["value"] == int(k[1:]) ** 2 for k in rows)
    computed = [p.name.split(".")[0] for p in (tmp_path / "computed").iterdir()]
    assert sorted(computed) == sorted(rows)  # each exactly once, by whichever worker claimed it
    assert not list((tmp_path / "claims").iterdir()) and not list(tmp_path.glob("cells/.*tmp"))


def test_a_killed_worker_leaves_the_store_readable_and_its_cell_is_taken_over(tmp_path):
    store = ResultStore(tmp_path)
    store.put("k000", {"value": 0})
    hang = _worker(tmp_path, 3, 9, "--hang", "k001")
    assert hang.stdout.readline().strip() == "claimed"
    assert not store.try_claim("k001")  # a live owner holds it
    os.kill(hang.pid, signal.SIGKILL)
    hang.wait()
    # what a kill during a write leaves: a temporary file beside the cells, never a cell
    (tmp_path / "cells" / ".k002.host.123.tmp").write_text('{"value": 4, "ce')
    assert set(store.rows()) == {"k000"}
    p = _worker(tmp_path, 3, 1)
    assert p.wait(timeout=60) == 0
    assert set(store.rows()) == {"k000", "k001", "k002"}  # the killed cell was computed again


def test_a_damaged_cell_is_reported_and_recomputed_not_fatal(tmp_path):
    store = ResultStore(tmp_path)
    store.put("k000", {"value": 0})
    (tmp_path / "cells" / "k001.json").write_text('{"value": 1, "cell": "k0')  # truncated
    (tmp_path / "cells" / "k002.json").write_text(json.dumps({"value": 2, "cell": "other"}))
    assert set(store.rows()) == {"k000"}
    assert set(store.damaged()) == {"k001", "k002"}
    assert "k001" not in store
    p = _worker(tmp_path, 3, 2)
    assert p.wait(timeout=60) == 0
    assert set(store.rows()) == {"k000", "k001", "k002"} and not store.damaged()


def test_a_stale_claim_is_taken_over(tmp_path):
    store = ResultStore(tmp_path, stale_after=0.5)
    claim = tmp_path / "claims" / "k.claim"
    claim.write_text(json.dumps({"host": "another-host", "pid": 1, "time": time.time()}))
    assert not store.try_claim("k")  # another machine's live claim
    time.sleep(0.6)
    assert store.try_claim("k")  # too old: abandoned
