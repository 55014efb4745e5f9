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
    n = 120  # 8 workers: under load the old exclusive-create-then-write claim let 2 compute a cell
    procs = [_worker(tmp_path, n, seed) for seed in range(8)]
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


def test_a_claim_being_written_is_not_taken_over_and_release_removes_only_its_own(tmp_path):
    # under load a reader saw a claim between its exclusive create and its write (empty), took
    # it for abandoned, and both workers computed the cell; claims are now written whole first
    store = ResultStore(tmp_path)
    claim = tmp_path / "claims" / "k.claim"
    claim.write_text("")  # fresh and unreadable: a writer without hard links at work
    assert not store.try_claim("k")
    old = time.time() - 3600
    os.utime(claim, (old, old))  # unreadable for an hour: damage
    assert store.try_claim("k")
    assert json.loads(claim.read_text())["pid"] == os.getpid()
    theirs = {"host": "another-host", "pid": 1, "time": time.time()}
    claim.write_text(json.dumps(theirs))
    store.release("k")  # not ours: left alone
    assert json.loads(claim.read_text()) == theirs
    assert [p.name for p in (tmp_path / "claims").iterdir()] == ["k.claim"]  # no temporaries


def test_a_fresh_claim_that_replaced_a_stale_one_is_put_back(tmp_path, monkeypatch):
    store = ResultStore(tmp_path, stale_after=0.5)
    claim = tmp_path / "claims" / "k.claim"
    claim.write_text(json.dumps({"host": "another-host", "pid": 1, "time": time.time() - 60}))
    fresh = {"host": "another-host", "pid": 2, "time": time.time()}
    judge = store._stale

    def judged_then_replaced(text, age):
        stale = judge(text, age)  # the old claim is judged stale ...
        os.remove(claim)  # ... and meanwhile another worker took it over and claimed the cell
        claim.write_text(json.dumps(fresh))
        return stale

    monkeypatch.setattr(store, "_stale", judged_then_replaced)
    assert not store.try_claim("k")  # it moved the fresh claim aside, saw so and put it back
    assert json.loads(claim.read_text()) == fresh
    assert [p.name for p in (tmp_path / "claims").iterdir()] == ["k.claim"]


def test_submitit_local_jobs_are_not_killed_after_two_minutes(tmp_path, monkeypatch):
    """submitit's local executor times a job out after 2 minutes by default; a cell on a busy
    machine takes longer (the slow tables test failed so). Without --slurm.timeout_min the local
    and debug executors get a day; a given timeout is passed on; SLURM keeps its own default."""
    import types

    from convitac.experiments import launch as launch_mod

    seen: list[dict] = []

    class FakeExecutor:
        def __init__(self, folder, cluster=None):
            self.cluster = cluster or "slurm"

        def update_parameters(self, **kw):
            seen.append(kw)

        def submit(self, fn, *args):
            return types.SimpleNamespace(result=lambda: None)

    fake = types.SimpleNamespace(AutoExecutor=FakeExecutor)
    monkeypatch.setattr("convitac.data.decode.optional_module", lambda *a: fake)
    # the local executor starts what is submitted at once: at most --jobs run together there
    running, most = [0], [0]

    class Handle:
        def result(self):
            running[0] -= 1

    def submit(self, fn, *args):
        running[0] += 1
        most[0] = max(most[0], running[0])
        return Handle()

    FakeExecutor.submit = submit
    jobs = [launch_mod.Job(key=f"k{i}", kind="train", config={}) for i in range(5)]
    for cluster, n, want_most in (("local", 2, 2), ("local", 1, 1), (None, 1, 5)):
        running[0] = most[0] = 0
        launch_mod._run_submitit(jobs, tmp_path, launch_mod.Launch("submitit", n, cluster))
        assert most[0] == want_most and running[0] == 0, (cluster, n, most)
    for cluster, slurm, want in (
        ("local", {}, launch_mod.LOCAL_TIMEOUT_MIN),
        ("debug", {}, launch_mod.LOCAL_TIMEOUT_MIN),
        ("local", {"timeout_min": 30}, 30),
        (None, {}, None),  # SLURM: its partition's default
    ):
        seen.clear()
        launch = launch_mod.Launch(launcher="submitit", cluster=cluster, slurm=slurm)
        launch_mod._run_submitit([], tmp_path, launch)
        assert seen[0].get("timeout_min") == want, (cluster, slurm, seen)


def test_a_restored_store_reruns_a_stage1_only_for_a_cell_that_needs_its_missing_weights(
    tmp_path, monkeypatch
):
    """Cells copied from docs/results/*/cells/ onto another machine keep the Stage-1 rows, not the
    encoder files they point to: a new cell reruns that Stage 1; finished cells rerun nothing."""
    from convitac.experiments import launch

    ran = []

    def fake_compute(job, out):
        ran.append(job.key)
        if job.kind == "stage1":
            path = Path(out) / f"{job.key}.pt"
            path.write_text("weights")
            return {"kind": "stage1", "path": str(path), "wall_s": 1.0}
        assert Path(ResultStore(out).get(job.needs)["path"]).exists()
        return {"kind": "train", "test_accuracy": 0.5, "wall_s": 1.0}

    monkeypatch.setattr(launch, "compute", fake_compute)
    store = ResultStore(tmp_path)
    gone = str(tmp_path / "elsewhere" / "encoder.pt")  # the path the other machine wrote
    store.put("s1-a", {"kind": "stage1", "path": gone, "wall_s": 1.0})
    store.put("cell-done", {"kind": "train", "test_accuracy": 0.7, "wall_s": 1.0})
    s1 = launch.Job("s1-a", "stage1", {})
    done = launch.Job("cell-done", "train", {}, needs="s1-a")
    launch.execute([s1, done], tmp_path)
    assert ran == []  # nothing to compute: the missing weights are not needed
    new = launch.Job("cell-new", "train", {}, needs="s1-a")
    launch.execute([s1, done, new], tmp_path)
    assert ran == ["s1-a", "cell-new"]
    assert Path(ResultStore(tmp_path).get("s1-a")["path"]).exists()


def test_a_killed_parent_takes_its_workers_with_it(tmp_path):
    """kill -9 of `convitac study --jobs 2`: its worker processes die with it (no orphans)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    def children(pid):
        out = []
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    fields = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                if int(fields[1]) == pid:
                    out.append(int(d))
        return out

    def alive(pid):
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            return False
        return state != "Z"

    cmd = [sys.executable, "-m", "convitac", "study", "--variants", "no_cec,learned",
           "--seeds", "0", "1", "--out", str(tmp_path / "s"), "--jobs", "2",
           "--synthetic.num_samples", "400", "--synthetic.num_objects", "60",
           "--data.image_size", "32", "--data.vision_frames", "2", "--data.touch_frames", "2",
           "--model.name", "test_convitac", "--train.epochs", "50", "--run.progress", "false"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    workers = []
    while time.time() < deadline and proc.poll() is None:
        workers = [c for c in children(proc.pid) if "python" in open(f"/proc/{c}/cmdline").read()]
        if len(workers) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None and len(workers) >= 2, "the study did not start its workers"
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(alive(w) for w in workers):
        time.sleep(0.2)
    left = [w for w in workers if alive(w)]
    for w in left:  # clean up before failing
        os.kill(w, signal.SIGKILL)
    assert not left, f"orphan workers {left} kept running after their parent was killed"


def test_a_second_run_waits_for_the_cells_another_process_computes(tmp_path, monkeypatch, capsys):
    import json
    import socket
    import subprocess
    import threading
    import time

    from convitac.experiments import launch
    from convitac.experiments.launch import Job, Launch, wait_for_others
    from convitac.experiments.store import ResultStore

    store = ResultStore(tmp_path)
    job = Job("k1", "train", {})
    other = subprocess.Popen(["sleep", "60"])
    try:
        claim = store._claim_file("k1")
        claim.parent.mkdir(parents=True, exist_ok=True)
        claim.write_text(
            json.dumps({"host": socket.gethostname(), "pid": other.pid, "time": time.time()})
        )
        monkeypatch.setattr(launch, "WAIT_POLL_S", 0.05)
        ran = []
        monkeypatch.setattr(launch, "run_one", lambda j, out, threads=None: ran.append(j.key))
        threading.Timer(0.5, lambda: store.put("k1", {"test_accuracy": 0.5})).start()
        wait_for_others(store, [job], tmp_path, Launch())
        assert "k1" in store and not ran  # waited; computed nothing itself
        assert "being computed by another process" in capsys.readouterr().out
        # a claim whose process is gone: this process computes the job itself
        job2 = Job("k2", "train", {})
        store._claim_file("k2").write_text(
            json.dumps({"host": socket.gethostname(), "pid": other.pid, "time": time.time()})
        )
        other.kill()
        other.wait()
        wait_for_others(store, [job2], tmp_path, Launch())
        assert ran == []  # nobody holds it: nothing to wait for, execute() computes it as usual
    finally:
        other.kill()
