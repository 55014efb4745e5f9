"""LeRobot datasets: the v3.0 fixtures written by LeRobot's own writer (AV1 and H.264, several
episodes per file) and a v2.1 fixture whose tactile video runs at twice the camera's rate.

The fixtures and the script that wrote them are in ``tests/data/fixtures/lerobot``."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from convitac.cli import main
from convitac.config import build_config
from convitac.data import create_dataset
from convitac.data.formats import lerobot
from convitac.data.formats.cache import decode_frames
from convitac.data.real.registry import prepare, verify
from convitac.data.tasks import declared_names
from convitac.errors import DataError, UserError

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
CAM = "observation.images.cam"
BASE = {
    "data.dataset": "lerobot",
    "data.vision_key": CAM,
    "data.vision_frames": 2,
    "data.touch_frames": 2,
    "data.image_size": 32,
}
TRAIN = [
    "--model.name",
    "test_convitac",
    "--model.conditioning",
    "none",
    "--train.epochs",
    "2",
    "--train.batch_size",
    "16",
    "--run.progress",
    "false",
    "--run.precision",
    "32-true",
]


def _data(**over):
    return build_config(None, {**BASE, **over}).data


def _args(d: dict) -> list[str]:
    return [x for k, v in d.items() for x in (f"--{k}", str(v))]


def test_v30_episodes_share_a_video_file_and_each_window_reads_its_own_frames():
    data = _data(
        **{
            "data.root": str(FIX / "v30_av1"),
            "data.touch_key": "observation.images.gel_left,observation.images.gel_right",
        }
    )
    layout = lerobot.read_layout(str(FIX / "v30_av1"))
    assert layout.version == "v3.0" and len(layout.episodes) == 9
    entries, problems = lerobot.index(data)
    assert not problems and len(entries) == 9 * 11  # 12 frames, windows of 2
    first_of_ep1 = [e for e in entries if e.meta["sequence_id"] == "episode_1"][0]
    # episode 1 starts at 0.4 s of the shared mp4: file frames 12 and 13 at 30 fps
    assert [f.index for f in first_of_ep1.vision] == [12, 13]
    # two fingers: left's two frames, then right's
    assert [f.path.parent.parent.name for f in first_of_ep1.touch] == [
        "observation.images.gel_left"
    ] * 2 + ["observation.images.gel_right"] * 2
    assert [f.index for f in first_of_ep1.touch] == [12, 13, 12, 13]
    # the task strings label the episodes, in task_index order
    assert declared_names(build_config(None, {**BASE, "data.root": str(FIX / "v30_av1")})) == {
        "material": ["press the sponge", "press the wood", "press the metal"]
    }
    assert {e.labels["material"] for e in entries if e.meta["sequence_id"] == "episode_4"} == {1}


def test_timestamp_pairing_with_a_faster_tactile_stream():
    cam = np.arange(10) / 30
    for fps in (60, 150):
        touch = np.arange(int(10 * fps / 30)) / fps
        windows, gaps = lerobot.window_plan(cam, [touch], [fps], 2, 3, 1, 1, 30)
        assert not gaps and len(windows) == 9
        for cams, (picked,) in windows:
            j = cams[-1]
            # three times spread over the camera window [t(j-1), t(j)]: its ends and its middle
            want = np.array([(j - 1) / 30, (j - 0.5) / 30, j / 30])
            np.testing.assert_allclose(touch[picked], want, atol=0.5 / fps + 1e-9)
            assert picked[-1] == round(j * fps / 30)
    # equal rates: the camera's own frame numbers
    windows, _ = lerobot.window_plan(cam, [cam], [30], 3, 3, 2, 1, 30)
    assert all(c == p for c, (p,) in windows)
    # one camera frame: the touch spans Nt - 1 camera strides ending at it
    windows, _ = lerobot.window_plan(cam, [np.arange(20) / 60], [60], 1, 2, 1, 1, 30)
    assert windows[0] == ([1], [[0, 2]]) and windows[2] == ([3], [[4, 6]])  # frame 0 has no past
    # a hole in the tactile stream is a gap, not a silently far frame
    holey = np.delete(np.arange(20) / 60, [9, 10, 11])
    windows, gaps = lerobot.window_plan(cam, [holey], [60], 1, 1, 1, 1, 30)
    assert [j for j, _ in gaps] == [5] and len(windows) == 9


def test_v21_pairs_a_60fps_tactile_video_with_the_30fps_camera_by_timestamp():
    data = _data(
        **{
            "data.root": str(FIX / "v21"),
            "data.touch_key": "observation.images.gel",
            "data.touch_frames": 3,
        }
    )
    layout = lerobot.read_layout(str(FIX / "v21"))
    assert layout.version == "v2.1" and layout.key_fps("observation.images.gel") == 60
    entries, problems = lerobot.index(data)
    assert not problems and len(entries) == 6 * 9
    some = entries[:3] + entries[-3:]
    frames = decode_frames([f for e in some for f in e.vision + e.touch], 32)
    stamps = [int(np.round((f[:, :2, :2].mean() - 40) / 8)) for f in frames]  # its own number
    for k, e in enumerate(some):
        j = e.meta["frame"]
        got = stamps[k * 5 : (k + 1) * 5]
        assert got[:2] == [j - 1, j]  # camera frames
        assert got[2:] == [2 * j - 2, 2 * j - 1, 2 * j]  # the tactile frames at the same times


def test_label_sources_task_map_feature_and_csv():
    root = str(FIX / "v30_h264")
    base = {"data.root": root, "data.touch_key": "observation.images.gel"}
    by_map = _data(**base, **{"data.label_map": str(FIX / "tasks.json")})
    entries, problems = lerobot.index(by_map)
    assert not problems
    assert lerobot.class_names(by_map) == {"material": ["metal", "sponge", "wood"]}
    feature = _data(**base, **{"data.labels": "feature:material"})
    assert lerobot.class_names(feature) == {"material": ["material_0", "material_1", "material_2"]}
    by_feature, _ = lerobot.index(feature)
    # the same objects: the map's names and the feature's integers agree episode by episode
    names = ["metal", "sponge", "wood"]
    order = ["sponge", "wood", "metal"]
    assert [order[e.labels["material"]] for e in by_feature] == [
        names[e.labels["material"]] for e in entries
    ]
    csv = _data(**base, **{"data.labels": str(FIX / "labels.csv")})
    rows, _ = lerobot.index(csv)
    assert lerobot.class_names(csv) == {
        "material": ["metal", "sponge", "wood"],
        "hardness": ["soft", "hard"],  # integers 0/1 of a binary task: its usual names
    }
    assert {e.meta["object_id"] for e in rows} == {f"object_{i}" for i in range(6)}
    assert {(e.meta["object_id"], e.labels["hardness"]) for e in rows if e.meta["frame"] == 1} == {
        (f"object_{i}", int(i % 3 != 0)) for i in range(6)
    }


def test_problems_are_named_by_episode_and_frame(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(FIX / "v21", root)
    labels = tmp_path / "labels.csv"
    labels.write_text("episode_index,material\n0,sponge\n1,wood\n2,metal\n3,sponge\n4,wood\n")
    (root / "videos/chunk-000/observation.images.gel/episode_000002.mp4").write_bytes(
        b"not a video"
    )
    data = _data(
        **{
            "data.root": str(root),
            "data.touch_key": "observation.images.gel",
            "data.labels": str(labels),
            "data.vision_frames": 12,  # episodes have 10 frames
        }
    )
    _, problems = verify("lerobot", data)
    kinds = {(p.kind, p.path.split()[-1]) for p in problems}
    assert ("unreadable_video", "2") in kinds  # the broken tactile video of episode 2
    assert ("short_episode", "0") in kinds
    data.vision_frames = 2
    _, problems = verify("lerobot", data)
    assert {(p.kind, p.path.split()[-1]) for p in problems} == {
        ("unreadable_video", "2"),
        ("no_label", "5"),  # episode 5 is not in the labels file
    }
    named = {f"data.{k}": getattr(data, k) for k in ("root", "touch_key", "labels")}
    with pytest.raises(DataError, match="no_label"):
        create_dataset(build_config(None, {**BASE, **named}))
    data.touch_key = "observation.images.nope"
    with pytest.raises(UserError, match="no video feature 'observation.images.nope'.*gel"):
        lerobot.index(data)
    data.touch_key = None
    with pytest.raises(UserError, match="--data.touch_key"):
        lerobot.index(data)


def test_prepare_caches_what_the_in_memory_decode_gives(tmp_path):
    over = {"data.root": str(FIX / "v30_h264"), "data.touch_key": "observation.images.gel"}
    cfg = build_config(None, {**BASE, **over})
    direct = create_dataset(cfg)
    out = prepare("lerobot", cfg.data, tmp_path / "cache", progress=False)
    assert (out / "stats.json").is_file()
    cached = create_dataset(build_config(None, {**BASE, **over, "data.cache": str(out)}))
    assert direct.keys() == cached.keys()
    for split in direct:
        a, b = direct[split], cached[split]
        assert len(a) == len(b)
        np.testing.assert_array_equal(a[0]["touch"], b[0]["touch"])
        np.testing.assert_array_equal(a[len(a) - 1]["vision"], b[len(b) - 1]["vision"])
    # the class names survive the cache, even with no dataset root beside it
    names = lerobot.class_names(cfg.data)
    only_cache = build_config(None, {**BASE, "data.touch_key": over["data.touch_key"],
                                     "data.cache": str(out)})  # fmt: skip
    assert lerobot.class_names(only_cache.data) == names and "material" in names
    from convitac.data.tasks import declared_names

    assert declared_names(only_cache) == names
    # a cache prepared with other keys is refused
    other = {**BASE, **over, "data.cache": str(out), "data.labels": "feature:material"}
    with pytest.raises(DataError, match="labels"):
        create_dataset(build_config(None, other))


@pytest.mark.parametrize(
    "root,touch",
    [
        ("v30_av1", "observation.images.gel_left,observation.images.gel_right"),
        ("v21", "observation.images.gel"),
    ],
)
def test_train_then_eval_reproduces_eval_json(tmp_path, root, touch):
    d = {**BASE, "data.root": str(FIX / root), "data.touch_key": touch}
    d["data.labels"] = str(FIX / "labels.csv")
    run = ["--run.out_dir", str(tmp_path), "--run.name", "r"]
    assert main(["train", *_args(d), *TRAIN, *run]) == 0
    saved = json.loads((tmp_path / "r" / "eval.json").read_text())
    assert main(["eval", str(tmp_path / "r"), "--out", str(tmp_path / "ev.json")]) == 0
    again = json.loads((tmp_path / "ev.json").read_text())
    for key in ("accuracy", "macro_f1", "confusion", "n", "class_names"):
        assert again[key] == saved[key], key


def _labels(tmp_path, text):
    path = tmp_path / "labels.csv"
    path.write_text(text)
    return path


def test_label_values_follow_the_one_rule_every_format_shares(tmp_path):
    from convitac.errors import DataError

    base = {"data.root": str(FIX / "v30_h264"), "data.touch_key": "observation.images.gel"}
    seven = _labels(tmp_path, "episode_index,hardness\n0,0\n1,7\n")
    with pytest.raises(DataError, match=r"hardness is binary .*got label 7"):
        lerobot.class_names(_data(**base, **{"data.labels": str(seven)}))
    mixed = _labels(tmp_path, "episode_index,material\n0,wood\n1,3\n")
    with pytest.raises(DataError, match=r"material mixes class names \('wood'\) and integers"):
        lerobot.class_names(_data(**base, **{"data.labels": str(mixed)}))


def test_the_same_stream_as_both_modalities_is_refused():
    from convitac.errors import UserError

    same = _data(**{"data.root": str(FIX / "v30_h264"), "data.touch_key": "observation.images.cam"})
    with pytest.raises(UserError, match="name the same stream twice"):
        lerobot.index(same)


def test_data_verify_reports_labels_of_episodes_the_dataset_lacks(tmp_path, capsys):
    from convitac.cli import main

    labels = _labels(
        tmp_path,
        "episode_index,material\n" + "".join(f"{i},m{i % 3}\n" for i in range(6)) + "41,m0\n",
    )
    args = ["data", "verify", "--data.dataset", "lerobot", "--data.root", str(FIX / "v30_h264"),
            "--data.vision_key", "observation.images.cam",
            "--data.touch_key", "observation.images.gel", "--data.labels", str(labels)]  # fmt: skip
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "unknown_episode" in out and "episode 41 is not in the dataset" in out


def test_skip_missing_counts_the_windows_of_an_episode_it_drops(tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(FIX / "v21", root)
    labels = _labels(
        tmp_path, "episode_index,material\n" + "".join(f"{i},m{i % 3}\n" for i in range(6))
    )
    (root / "videos/chunk-000/observation.images.gel/episode_000002.mp4").write_bytes(b"broken")
    over = {"data.root": str(root), "data.touch_key": "observation.images.gel",
            "data.labels": str(labels), "data.skip_missing": True}  # fmt: skip
    splits = create_dataset(build_config(None, {**BASE, **over}))
    kept = sum(len(s) for s in splits.values())
    out = capsys.readouterr().out
    lost = 10 - BASE.get("data.vision_frames", 2) + 1  # one episode's windows (10 frames)
    assert f"skipped {lost} of {kept + lost} samples over 1 problem(s)" in out
