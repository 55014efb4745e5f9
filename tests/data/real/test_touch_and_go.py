import shutil

import pytest

from convitac.data import create_dataset
from convitac.data.real import prepare, splits_for, verify
from convitac.data.real.touch_and_go import SOFT, parse_category_reference, window
from convitac.errors import DataError
from tests.data.fixtures import TAG_RUNS, frame_colour, make_touch_and_go, real_cfg, write_video


@pytest.fixture()
def tag(tmp_path):
    return make_touch_and_go(tmp_path / "tag")


def _cfg(root, **over):
    return real_cfg(
        "touch_and_go",
        root,
        **{"data.vision_frames": 3, "data.touch_frames": 3, "run.progress": "false", **over},
    )


def _prepared(tag, tmp_path, **over):
    cfg = _cfg(tag, **over)
    cfg.data.cache = str(prepare("touch_and_go", cfg.data, tmp_path / "cache", progress=False))
    return cfg


def test_counts_labels_and_splits_from_the_published_lists(tag, tmp_path):
    s = create_dataset(_prepared(tag, tmp_path))  # run 2 has videos only: decoded by prepare
    assert len(s["train"]) == 12 + 11 and len(s["test"]) == 11
    y = s["train"].labels
    assert sorted(set(y["material"].tolist())) == [3, 7]
    assert set(y["hardness"][y["material"] == 7].tolist()) == {0} and 7 in SOFT  # leather is soft
    assert set(y["hardness"][y["material"] == 3].tolist()) == {1}
    assert set(y["roughness"][y["material"] == 7].tolist()) == {1}
    assert set(y["roughness"][y["material"] == 3].tolist()) == {-1}  # no rough label for run 2
    assert set(s["test"].labels["roughness"].tolist()) == {0}
    assert not set(s["train"].object_ids) & set(s["test"].object_ids)


def test_vision_and_touch_pair_by_frame_index_in_run_windows(tag, tmp_path):
    train = create_dataset(_prepared(tag, tmp_path))["train"]
    for i in range(len(train)):
        run = TAG_RUNS.index(train.meta["object_id"][i])
        idx = train.meta["frame"][i]
        frames = window(idx, (1 if run == 0 else 2, 12), 3, 1)
        assert idx in frames
        for j, f in enumerate(frames):
            assert (
                abs(float(train.frames("vision")[i, j].mean()) - frame_colour(run, f, False)) <= 3
            )
            assert abs(float(train.frames("touch")[i, j].mean()) - frame_colour(run, f, True)) <= 3


def test_window_stays_inside_the_run():
    assert window(10, (1, 12), 3, 1) == [8, 9, 10]
    assert window(1, (1, 12), 3, 1) == [1, 2, 3]  # shifted forward at the run's start
    assert window(12, (1, 12), 3, 2) == [8, 10, 12]


def test_extracted_frames_read_directly_and_videos_decode_in_memory_or_need_prepare(
    tag, monkeypatch
):
    from convitac.data.formats import cache

    s = create_dataset(_cfg(tag))  # run 2 is videos only: decoded once, in memory
    assert sum(len(v) for v in s.values()) > 12
    monkeypatch.setattr(cache, "MEMORY_LIMIT", 1000)  # a dataset too large for memory
    with pytest.raises(DataError, match="would take .* GiB decoded.*convitac data prepare"):
        create_dataset(_cfg(tag))
    monkeypatch.undo()
    shutil.rmtree(tag / "dataset" / TAG_RUNS[2])
    with pytest.raises(DataError, match="missing_folder"):
        create_dataset(_cfg(tag))
    s = create_dataset(_cfg(tag, **{"data.skip_missing": "true"}))
    assert len(s["train"]) == 12
    sample = s["train"][0]
    assert sample["vision"].shape == (3, 3, 16, 16) and sample["touch"].shape == (3, 3, 16, 16)
    assert sample["labels"]["material"] == 7


def test_random_protocol_is_disjoint_by_run(tag, tmp_path):
    s = create_dataset(
        _prepared(tag, tmp_path, **{"data.protocol": "random", "data.test_fraction": 0.34})
    )
    assert not set(s["train"].object_ids) & set(s["test"].object_ids)
    with pytest.raises(ValueError, match="protocols are"):
        splits_for("touch_and_go", _cfg(tag, **{"data.protocol": "mvitac"}).data)


def test_a_tree_as_downloaded_is_valid(tag):
    entries, problems = verify("touch_and_go", _cfg(tag).data)
    assert problems == [] and len(entries) == 34
    for run in TAG_RUNS[:2]:  # videos only, frames not yet extracted, is valid too
        shutil.rmtree(tag / "dataset" / run / "video_frame")
        shutil.rmtree(tag / "dataset" / run / "gelsight_frame")
    entries, problems = verify("touch_and_go", _cfg(tag).data)
    assert problems == [] and {f.kind for e in entries for f in e.vision} == {"video"}


def test_category_reference_is_parsed_robustly(tag):
    ref = parse_category_reference(tag / "category_reference.txt")
    assert ref[0] == "Concrete" and ref[7] == "Leather" and 1 in ref


def test_verify_finds_every_planted_problem(tag):
    (
        tag / "dataset" / TAG_RUNS[0] / "gelsight_frame" / "0000000005.jpg"
    ).unlink()  # partial download
    (tag / "dataset" / TAG_RUNS[1] / "video_frame" / "0000000003.png").write_bytes(b"garbage")
    with (tag / "train.txt").open("a") as fh:
        fh.write("20220101_000000/0000000004.jpg,25\n")  # label out of range
        fh.write("this is not a split line\n")
        fh.write("20991231_000000/0000000001.jpg,4\n")  # missing run directory
    (tag / "dataset" / TAG_RUNS[2] / "gelsight.mp4").write_bytes(b"not a video")
    _, problems = verify("touch_and_go", _cfg(tag).data)
    kinds = {p.kind for p in problems}
    assert kinds >= {
        "missing_frame",
        "unreadable_image",
        "bad_label",
        "bad_split_line",
        "missing_folder",
        "unreadable_video",
    }
    text = "\n".join(map(str, problems))
    for needle in (
        "0000000005.jpg",
        "0000000003.png",
        "train.txt:",
        "20991231_000000",
        "gelsight.mp4",
    ):
        assert needle in text


def test_training_on_a_tree_with_problems_fails_unless_skipping(tag, tmp_path):
    (tag / "dataset" / TAG_RUNS[0] / "gelsight_frame" / "0000000005.jpg").unlink()
    cfg = _cfg(tag)
    with pytest.raises(DataError, match=r"missing_frame: .*0000000005\.jpg"):
        prepare("touch_and_go", cfg.data, tmp_path / "c", progress=False)
    cfg.data.skip_missing = True
    cfg.data.cache = str(prepare("touch_and_go", cfg.data, tmp_path / "c", progress=False))
    assert (
        len(create_dataset(cfg)["train"]) == 23 - 3
    )  # the windows that needed frame 5 were skipped


def test_video_shorter_than_the_list_is_reported(tag):
    write_video(tag / "dataset" / TAG_RUNS[2] / "video.mp4", [1, 2, 3])
    _, problems = verify("touch_and_go", _cfg(tag).data)
    assert any(
        p.kind == "missing_frame" and "video.mp4" in p.path and "has 3" in p.detail
        for p in problems
    )
