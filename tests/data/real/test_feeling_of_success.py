import json

import h5py
import numpy as np
import pytest

from convitac.data import create_dataset
from convitac.data.real import prepare, verify
from convitac.errors import DataError
from tests.data.fixtures import FOS_OBJECTS, make_feeling_of_success, real_cfg


def _cfg(root, **over):
    return real_cfg("feeling_of_success", root, **{"data.task": "grasp", **over})


def test_index_reads_attributes_and_prepare_decodes_the_during_stage(tmp_path):
    root = make_feeling_of_success(tmp_path / "fos")
    entries, problems = verify("feeling_of_success", _cfg(root).data)
    assert problems == [] and len(entries) == 12
    cfg = _cfg(root, **{"data.test_fraction": 0.34})
    in_memory = create_dataset(cfg)  # no cache: the HDF5 arrays are decoded once, in memory
    cfg.data.cache = str(
        prepare("feeling_of_success", cfg.data, tmp_path / "cache", progress=False)
    )
    s = create_dataset(cfg)
    for split, ds in s.items():  # the same samples either way
        assert (ds.frames("touch") == in_memory[split].frames("touch")).all()
    assert sum(len(v) for v in s.values()) == 12
    assert not set(s["train"].object_ids) & set(s["test"].object_ids)
    ds = s["train"]
    assert ds.frames("vision").shape[1:] == (1, 3, 16, 16) and ds.frames("touch").shape[1:] == (
        2,
        3,
        16,
        16,
    )
    for i in range(len(ds)):
        f, g = (int(x.strip("i").split("_")[-1]) for x in ds.meta["sequence_id"][i].split("/"))
        assert round(float(ds.frames("vision")[i, 0].mean())) == 10 * g + f
        assert (
            round(float(ds.frames("touch")[i, 0].mean())) == 100 + g
            and round(float(ds.frames("touch")[i, 1].mean())) == 200 + g
        )
        assert ds.labels["grasp"][i] == (f + g) % 2
        assert ds.labels["material"][i] == -1


def test_grasps_are_sorted_numerically(tmp_path):
    root = make_feeling_of_success(tmp_path / "fos", files=1, grasps=12)
    entries, _ = verify("feeling_of_success", _cfg(root).data)
    assert [e.meta["sequence_id"].split("/")[1] for e in entries][:3] == ["i0", "i1", "i2"]
    assert entries[-1].meta["sequence_id"].endswith("/i11")


def test_objects_protocol_uses_explicit_lists(tmp_path):
    root = make_feeling_of_success(tmp_path / "fos")
    lists = tmp_path / "objects.json"
    lists.write_text(json.dumps({"train": FOS_OBJECTS[:4], "test": FOS_OBJECTS[4:]}))
    cfg = _cfg(root, **{"data.protocol": "objects", "data.split_file": str(lists)})
    cfg.data.cache = str(
        prepare("feeling_of_success", cfg.data, tmp_path / "cache", progress=False)
    )
    s = create_dataset(cfg)
    assert set(s["train"].object_ids) <= set(FOS_OBJECTS[:4]) and set(s["test"].object_ids) <= set(
        FOS_OBJECTS[4:]
    )


def test_mvitac_protocol_ships_the_32_8_object_lists(tmp_path):
    from convitac.data.real.feeling_of_success import MVITAC_OBJECTS

    assert len(MVITAC_OBJECTS["train"]) == 32 and len(MVITAC_OBJECTS["test"]) == 8
    assert not set(MVITAC_OBJECTS["train"]) & set(MVITAC_OBJECTS["test"])
    root = make_feeling_of_success(tmp_path / "fos")
    cfg = _cfg(root, **{"data.protocol": "mvitac"})
    cfg.data.cache = str(
        prepare("feeling_of_success", cfg.data, tmp_path / "cache", progress=False)
    )
    s = create_dataset(cfg)
    assert set(s["train"].object_ids) == {"cinnamon", "potato", "lime"}
    assert set(s["test"].object_ids) == {"metal_can", "soft_zebra"}  # unlisted_mug is left out
    # a protocol without a val split gets one carved from its training objects
    cfg.data.val_fraction = 0.34
    v = create_dataset(cfg)
    assert len(set(v["val"].object_ids)) == 1
    assert set(v["train"].object_ids) | set(v["val"].object_ids) == {"cinnamon", "potato", "lime"}
    assert not set(v["train"].object_ids) & set(v["val"].object_ids)
    assert set(v["test"].object_ids) == {"metal_can", "soft_zebra"}
    cfg.data.val_fraction = 0.9  # 3 training objects cannot give 3 to val and keep one
    with pytest.raises(ValueError, match="cannot carve data.val_fraction=0.9"):
        create_dataset(cfg)


def test_problems_name_the_file_and_grasp(tmp_path):
    root = make_feeling_of_success(tmp_path / "fos")
    with h5py.File(root / "calandra_corl2017_001.h5", "a") as fh:
        del fh["data/i2/gelsightB_during"]
        fh["data/i3/kinectA_rgb_during"][...] = 0
        del fh["data/i3/kinectA_rgb_during"]
        fh["data/i3"].create_dataset("kinectA_rgb_during", data=np.zeros((5, 5), np.uint8))
    (root / "calandra_corl2017_002.h5").write_bytes(b"truncated download")
    _, problems = verify("feeling_of_success", _cfg(root).data)
    text = "\n".join(map(str, problems))
    assert (
        "missing_key: " in text
        and "calandra_corl2017_001.h5:data/i2" in text
        and "gelsightB_during" in text
    )
    assert "bad_image: " in text and "data/i3" in text
    assert "unreadable_file: " in text and "calandra_corl2017_002.h5" in text
    with pytest.raises(DataError, match="calandra_corl2017_001.h5:data/i2"):
        prepare("feeling_of_success", _cfg(root).data, tmp_path / "c", progress=False)
