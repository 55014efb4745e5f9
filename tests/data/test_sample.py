import numpy as np
import pytest
import torch

from convitac.data.sample import ArrayDataset, collate, make_sample


def _sample(nv=2, nt=3, size=8, label=1):
    return make_sample(
        torch.zeros(nv, 3, size, size, dtype=torch.uint8),
        torch.ones(nt, 3, size, size, dtype=torch.uint8),
        {"material": label},
        {"dataset": "x", "object_id": "o1", "sequence_id": "s1", "frame": 0},
    )


def test_schema_fills_unknown_labels():
    s = _sample()
    assert s["labels"] == {"material": 1, "hardness": -1, "roughness": -1, "grasp": -1}
    assert s["vision"].shape == (2, 3, 8, 8) and s["touch"].shape == (3, 3, 8, 8)


def test_schema_rejects_bad_tensors_and_labels():
    with pytest.raises(ValueError, match=r"vision must be \(N, 3, H, W\) uint8"):
        make_sample(
            torch.zeros(3, 8, 8, dtype=torch.uint8),
            torch.zeros(1, 3, 8, 8, dtype=torch.uint8),
            {},
            {},
        )
    with pytest.raises(ValueError, match="touch must be"):
        make_sample(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), torch.zeros(1, 3, 8, 8), {}, {})
    with pytest.raises(ValueError, match="unknown label keys"):
        _sample_with = make_sample(
            torch.zeros(1, 3, 8, 8, dtype=torch.uint8),
            torch.zeros(1, 3, 8, 8, dtype=torch.uint8),
            {"colour": 1},
            {},
        )
        del _sample_with


def test_collate_shapes_with_unequal_frame_counts():
    b = collate([_sample(label=i) for i in range(4)])
    assert b["vision"].shape == (4, 2, 3, 8, 8) and b["vision"].dtype == torch.uint8
    assert b["touch"].shape == (4, 3, 3, 8, 8)
    assert b["labels"]["material"].tolist() == [0, 1, 2, 3]
    assert b["labels"]["grasp"].tolist() == [-1] * 4
    assert b["meta"]["object_id"] == ["o1"] * 4


def test_array_dataset_batch_matches_items():
    rng = np.random.default_rng(0)
    ds = ArrayDataset(
        vision=rng.integers(0, 255, (5, 1, 3, 4, 4), dtype=np.uint8),
        touch=rng.integers(0, 255, (5, 2, 3, 4, 4), dtype=np.uint8),
        labels={"material": np.arange(5)},
        meta={"object_id": list("abcde")},
    )
    batch = ds.get_batch(np.array([3, 1]))
    assert torch.equal(batch["vision"][0], ds[3]["vision"])
    assert batch["labels"]["material"].tolist() == [3, 1]
    assert batch["labels"]["hardness"].tolist() == [-1, -1]
    with pytest.raises(ValueError, match="'material' has 2 entries for 5 samples"):
        ArrayDataset(ds.vision, ds.touch, {"material": np.arange(2)})
