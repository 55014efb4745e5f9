"""On a robot: record sources into a LeRobot v3.0 dataset, predict on live streams, and a predict
that imports no torch under ONNX Runtime."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from convitac.cli import main
from convitac.config import build_config
from convitac.data.formats.lerobot import read_layout, video_times
from convitac.deploy.live import Source, SourceError, merged
from convitac.engine.train import train
from tests.engine.test_engine import TINY

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data" / "fixtures" / "lerobot"))
from make_fixtures import camera, tactile, write_mp4  # noqa: E402  (the fixtures' scenes)

CAM, GEL = "observation.images.cam", "observation.images.gel"
ROOT = Path(__file__).resolve().parents[2]


def mark(img: np.ndarray, k: int) -> np.ndarray:
    """The frame with its number k in three grey 8x8 blocks, its base-8 digits at 30 + 28 per
    step: far enough apart that a lossy H.264 encode cannot move one digit into the next."""
    img = img.copy()
    for d in range(3):
        img[:8, 8 * d : 8 * d + 8] = 30 + 28 * ((k // 8 ** (2 - d)) % 8)
    return img


def number_of(frame: np.ndarray) -> int:
    digits = [round((float(frame[2:6, 8 * d + 2 : 8 * d + 6].mean()) - 30) / 28) for d in range(3)]
    return 64 * digits[0] + 8 * digits[1] + digits[2]


def videos(folder: Path, n_cam: int = 48, cam_fps: int = 30, gel_fps: int = 60):
    """A camera video and a tactile video of the same scene at two rates, each frame numbered."""
    rng = np.random.default_rng(0)
    n_gel = n_cam * gel_fps // cam_fps
    write_mp4(
        folder / "cam.mp4", [mark(camera(1, i / n_cam, rng), i) for i in range(n_cam)], cam_fps
    )
    write_mp4(folder / "gel.mp4", [mark(tactile(1, j / n_gel, 0, rng), j) for j in range(n_gel)], gel_fps)  # fmt: skip
    return folder / "cam.mp4", folder / "gel.mp4"


def decoded(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def record_args(out, cam, gel, *extra):
    return ["record", "--out", str(out), "--vision-source", str(cam), "--touch-source",
            str(gel), "--task", "wood", *extra]  # fmt: skip


def verify_args(root):
    return ["data", "verify", "--dataset", "lerobot", "--data.root", str(root),
            "--data.vision_key", CAM, "--data.touch_key", GEL]  # fmt: skip


def test_a_recording_of_two_rates_keeps_each_streams_frames_and_times_and_trains(tmp_path):
    cam, gel = videos(tmp_path)
    out = tmp_path / "ds"
    args = record_args(out, cam, gel, "--episodes", "3", "--episode-seconds", "0.5", "--no-pace")
    assert main(args) == 0
    layout = read_layout(str(out))
    assert layout.version == "v3.0" and len(layout.episodes) == 3
    assert layout.key_fps(CAM) == 30 and layout.key_fps(GEL) == 60
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_frames"] == 45 and info["features"][CAM]["shape"] == [32, 32, 3]
    for e, ep in enumerate(layout.episodes):
        assert ep.length == 15 and ep.tasks == ["wood"]
        # each stream keeps its own rate and times, from the episode's first camera frame
        t_cam, t_gel = video_times(ep.videos[CAM][0]), video_times(ep.videos[GEL][0])
        assert np.allclose(t_cam, np.arange(15) / 30, atol=1e-4)
        assert np.allclose(t_gel, np.arange(30) / 60, atol=1e-4)
        # and the frames are the sources' own: episode e holds camera frames 15e.. and
        # tactile frames 30e..
        assert [number_of(f) for f in decoded(ep.videos[CAM][0])] == list(
            range(15 * e, 15 * e + 15)
        )
        assert [number_of(f) for f in decoded(ep.videos[GEL][0])] == list(
            range(30 * e, 30 * e + 30)
        )
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [r["index"] for r in rows] == list(range(45))
    assert {r["episode_index"] for r in rows} == {0, 1, 2}
    assert rows[16]["frame_index"] == 1 and abs(rows[16]["timestamp"] - 1 / 30) < 1e-6
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats[CAM]["count"] == [45] and np.array(stats[CAM]["mean"]).shape == (3, 1, 1)
    assert main(verify_args(out)) == 0
    # a new run appends, and `train --data.dataset lerobot` trains on it unchanged
    assert main(record_args(out, cam, gel, "--episode-seconds", "0.5", "--no-pace")) == 0
    assert len(read_layout(str(out)).episodes) == 4
    assert main(verify_args(out)) == 0
    train_args = ["train", "--data.dataset", "lerobot", "--data.root", str(out),
                  "--data.vision_key", CAM, "--data.touch_key", GEL, "--data.image_size", "32",
                  "--data.vision_frames", "2", "--data.touch_frames", "2",
                  "--model.name", "test_convitac", "--model.conditioning", "none",
                  "--data.val_fraction", "0", "--data.test_fraction", "0",
                  "--train.epochs", "1", "--train.batch_size", "8", "--run.progress", "false",
                  "--run.out_dir", str(tmp_path / "runs"), "--run.name", "lr"]  # fmt: skip
    assert main(train_args) == 0
    assert (tmp_path / "runs" / "lr" / "best.ckpt").is_file()


def test_kill_minus_9_mid_episode_keeps_the_earlier_episodes_verified(tmp_path):
    cam, gel = videos(tmp_path, n_cam=150)  # 5 s at 30 fps, paced: killed part way
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "convitac", *record_args(out, cam, gel, "--episodes", "10",
           "--episode-seconds", "0.5")]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    info = out / "meta" / "info.json"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if info.is_file() and json.loads(info.read_text())["total_episodes"] >= 2:
            break
        time.sleep(0.05)
    time.sleep(0.2)  # inside the next episode
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = json.loads(info.read_text())["total_episodes"]
    assert 2 <= kept < 10
    assert main(verify_args(out)) == 0
    layout = read_layout(str(out))
    assert [ep.length for ep in layout.episodes] == [15] * kept
    # the killed episode's partial videos are gone after the next run, which appends after it
    assert main(record_args(out, cam, gel, "--episode-seconds", "0.5", "--no-pace")) == 0
    assert len(read_layout(str(out)).episodes) == kept + 1
    leftovers = [p for p in out.rglob(".*")]
    assert not leftovers, leftovers
    assert main(verify_args(out)) == 0


class _Silent(Source):
    """A source that opens and then never sends a frame (a stalled camera)."""

    def __init__(self, name):
        import queue
        import threading

        self.spec, self.name, self.pace, self.is_file = "/dev/video9", name, True, False
        self.queue, self.fps, self.frames, self.error = queue.Queue(), 30.0, 0, None
        self._stop, self._thread, self.stall_s = threading.Event(), None, 0.3

    def _run(self):
        self._stop.wait()

    def close(self):
        self._stop.set()


def test_a_stalled_or_missing_source_is_named(tmp_path, capsys):
    cam, _ = videos(tmp_path, n_cam=12)
    sources = [Source(str(cam), "cam", pace=False), _Silent("gel_left")]
    with pytest.raises(
        SourceError, match=r"gel_left source /dev/video9 stalled: no frame for 0\.3 s"
    ):
        list(merged(sources))
    for s in sources:
        s.close()
    missing = tmp_path / "nope.mp4"
    assert main(record_args(tmp_path / "ds", cam, missing, "--no-pace")) == 2
    assert f"gel source {missing}: no such video file" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()  # nothing written


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    cfg = build_config(None, {**TINY, "run.out_dir": str(tmp), "run.name": "m",
                              "model.conditioning": "none", "train.epochs": 1})  # fmt: skip
    res = train(cfg)
    assert main(["export", str(res["run_dir"]), "--format", "onnx"]) == 0
    return res["run_dir"]


def test_predict_live_on_file_sources_gives_predicts_labels_on_the_same_windows(model, tmp_path):
    cam, gel = videos(tmp_path, n_cam=20, gel_fps=45)  # two rates, so pairing by time matters
    offline = tmp_path / "offline.jsonl"
    live = tmp_path / "live.jsonl"
    both = [str(model), "--runtime", "torch"]
    assert main(["predict", *both, "--vision-video", str(cam), "--touch-video", str(gel),
                 "--pair", "time", "--out", str(offline)]) == 0  # fmt: skip
    assert main(["predict", *both, "--live", "--vision-source", str(cam), "--touch-source",
                 str(gel), "--no-pace", "--out", str(live), "--video", str(tmp_path / "a.mp4")]) == 0  # fmt: skip
    a = [json.loads(x) for x in offline.read_text().splitlines()]
    b = [json.loads(x) for x in live.read_text().splitlines()]
    assert len(a) == len(b) == 19  # one per camera frame after the first window (2 frames)
    assert [r["predicted"] for r in a] == [r["predicted"] for r in b]
    assert [r["touch_frame"] for r in a] == [r["touch_frame"] for r in b]
    assert all(abs(x["probability"] - y["probability"]) < 1e-5 for x, y in zip(a, b, strict=True))
    assert {"vision_t", "touch_t", "latency_ms", "top"} <= set(b[0])
    assert len(decoded(tmp_path / "a.mp4")) == 19  # the annotated side-by-side video
    # paced at the file's own rate: 20 frames at 30 fps take about 0.63 s
    t0 = time.perf_counter()
    assert main(["predict", *both, "--live", "--vision-source", str(cam), "--touch-source",
                 str(gel), "--out", str(live)]) == 0  # fmt: skip
    assert time.perf_counter() - t0 > 0.5


NO_TORCH = """
import sys
from convitac.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:  # --help
    code = e.code
assert code == 0, code
loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
print("TORCH" if loaded else "NO-TORCH", loaded[:3])
"""


def test_predict_under_onnxruntime_and_help_import_no_torch(model, tmp_path):
    frames = []
    rng = np.random.default_rng(1)
    from PIL import Image

    for i in range(4):
        p = tmp_path / f"f{i}.png"
        Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(p)
        frames.append(str(p))
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}

    def run(*args):
        res = subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True,
                             text=True, env=env, cwd=tmp_path, timeout=120)  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        return res.stdout

    assert "NO-TORCH" in run("--help")
    out_onnx = tmp_path / "onnx.jsonl"
    text = run("predict", str(model), "--runtime", "onnxruntime", "--vision", *frames[:2],
               "--touch", *frames[2:], "--out", str(out_onnx))  # fmt: skip
    assert "NO-TORCH" in text
    auto = run("predict", str(model), "--vision", *frames[:2], "--touch", *frames[2:])
    assert "NO-TORCH" in auto  # auto: the export holds model.onnx
    # the same answer as the torch runtime
    out_torch = tmp_path / "torch.jsonl"
    assert main(["predict", str(model), "--runtime", "torch", "--vision", *frames[:2],
                 "--touch", *frames[2:], "--out", str(out_torch)]) == 0  # fmt: skip
    a, b = (json.loads(p.read_text()) for p in (out_onnx, out_torch))
    assert a["predicted"] == b["predicted"] and abs(a["probability"] - b["probability"]) < 1e-4


def test_av1_on_request(tmp_path):
    import av

    cam, gel = videos(tmp_path, n_cam=12)
    out = tmp_path / "ds"
    assert main(record_args(out, cam, gel, "--codec", "av1", "--no-pace")) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"][GEL]["info"]["video.codec"] == "av1"
    (ep,) = read_layout(str(out)).episodes
    with av.open(str(ep.videos[GEL][0])) as c:
        assert c.streams.video[0].codec_context.name in (
            "libsvtav1",
            "libdav1d",
            "av1",
            "libaom-av1",
        )
    assert main(verify_args(out)) == 0
