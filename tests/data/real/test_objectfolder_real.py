import pytest

from convitac.data import create_dataset
from convitac.data.real import prepare, verify
from convitac.data.real.objectfolder_real import MATERIALS
from convitac.errors import DataError
from tests.data.fixtures import (
    OF_MATERIALS,
    make_objectfolder_benchmark,
    make_objectfolder_raw,
    real_cfg,
)


def _cfg(root, **over):
    return real_cfg(
        "objectfolder_real", root, **{"data.vision_frames": 2, "data.touch_frames": 2, **over}
    )


def test_benchmark_layout_counts_labels_and_pairing(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    s = create_dataset(_cfg(root, **{"data.protocol": "benchmark"}))
    assert {k: len(v) for k, v in s.items()} == {"train": 12, "val": 3, "test": 3}
    sample = s["train"][0]
    assert sample["vision"].shape == (1, 3, 16, 16) and sample["touch"].shape == (1, 3, 16, 16)
    obj = sample["meta"]["object_id"]
    assert sample["labels"]["material"] == MATERIALS.index(OF_MATERIALS[obj])
    assert sample["labels"]["hardness"] == -1  # the release has no hard/soft labels
    k, inst = list(OF_MATERIALS).index(obj), int(sample["meta"]["sequence_id"].split("/")[1])
    assert (
        int(sample["vision"].float().mean()) == 10 * k + inst
        and int(sample["touch"].float().mean()) == 100 + 10 * k + inst
    )


def test_default_protocol_is_a_seeded_70_30_split_by_object(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    a = create_dataset(_cfg(root))
    b = create_dataset(_cfg(root, **{"data.split_seed": 1}))
    assert not set(a["train"].object_ids) & set(a["test"].object_ids)
    assert len(set(a["test"].object_ids)) == 2  # round(0.3 * 6)
    assert not set(b["train"].object_ids) & set(b["test"].object_ids)
    again = create_dataset(_cfg(root))
    assert a["test"].object_ids == again["test"].object_ids


def test_properties_csv_adds_hardness_and_roughness(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    csv = tmp_path / "props.csv"
    csv.write_text("object,hardness,roughness\n1,1,0\n2,1,1\n")
    s = create_dataset(
        _cfg(root, **{"data.protocol": "benchmark", "data.properties_csv": str(csv)})
    )
    by_obj = {
        s["train"][i]["meta"]["object_id"]: s["train"][i]["labels"] for i in range(len(s["train"]))
    }
    assert (
        by_obj["1"]["hardness"] == 1
        and by_obj["2"]["roughness"] == 1
        and by_obj["3"]["hardness"] == -1
    )


def test_benchmark_problems_are_found(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    (root / "vision" / "2" / "1.png").unlink()
    (root / "touch" / "3" / "0.png").write_bytes(b"junk")
    (root / "label.json").write_text(
        '{"1": "Ceramic", "2": "Glass", "3": "Wood", "4": "Plastic", "5": "Iron", "6": "Unobtainium"}'
    )
    _, problems = verify("objectfolder_real", _cfg(root).data)
    kinds = {p.kind: p for p in problems}
    assert set(kinds) >= {"missing_frame", "unreadable_image", "bad_label"}
    assert (
        "vision/2/1.png" in kinds["missing_frame"].path
        and "touch/3/0.png" in kinds["unreadable_image"].path
    )
    assert any("Unobtainium" in str(p) for p in problems if p.kind == "bad_label")


def test_raw_layout_with_camera_videos_prepares_and_loads(tmp_path):
    root, csv = make_objectfolder_raw(tmp_path / "raw", tmp_path / "objects.csv")
    cfg = _cfg(root, **{"data.properties_csv": str(csv), "data.test_fraction": 0.25})
    entries, problems = verify("objectfolder_real", cfg.data)
    assert problems == [] and len(entries) == 8
    in_memory = create_dataset(cfg)  # no cache: the videos are decoded once, in memory
    cfg.data.cache = str(prepare("objectfolder_real", cfg.data, tmp_path / "cache", progress=False))
    s = create_dataset(cfg)
    for split, ds in s.items():  # the same samples either way
        assert (ds.frames("vision") == in_memory[split].frames("vision")).all()
    assert sum(len(v) for v in s.values()) == 8 and not set(s["train"].object_ids) & set(
        s["test"].object_ids
    )
    ds = s["train"]
    i = 0
    obj = int(ds.meta["object_id"][i])
    # the last two camera frames (3, 4) and the last two GelSight frames (2, 3) of the trial
    assert [round(float(ds.frames("vision")[i, j].mean())) for j in range(2)] == pytest.approx(
        [90 + obj, 120 + obj], abs=3
    )
    assert [round(float(ds.frames("touch")[i, j].mean())) for j in range(2)] == [40 + obj, 60 + obj]
    assert ds.labels["material"][i] == {1: 0, 2: 2, 3: 3, 4: 6}[obj]


def test_raw_layout_needs_a_material_table(tmp_path):
    root, _ = make_objectfolder_raw(tmp_path / "raw", tmp_path / "objects.csv")
    _, problems = verify("objectfolder_real", _cfg(root).data)
    assert any(p.kind == "missing_file" and "properties_csv" in p.path for p in problems)


def test_unknown_layout_is_named(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "something").mkdir()
    with pytest.raises(DataError, match="neither the benchmark release"):
        create_dataset(_cfg(tmp_path / "x"))
