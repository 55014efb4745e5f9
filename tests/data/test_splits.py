import numpy as np
import pytest

from convitac.data.splits import split_by_group, split_by_lists


def test_split_by_group_is_disjoint_and_complete():
    groups = [f"o{i % 10}" for i in range(100)]
    s = split_by_group(groups, 0.3, 0.1, seed=1)
    sets = {k: {groups[i] for i in v} for k, v in s.items()}
    assert (
        not sets["train"] & sets["test"]
        and not sets["train"] & sets["val"]
        and not sets["val"] & sets["test"]
    )
    assert sum(len(v) for v in s.values()) == 100
    assert len(sets["test"]) == 3 and len(sets["val"]) == 1
    again = split_by_group(groups, 0.3, 0.1, seed=1)
    assert all(np.array_equal(s[k], again[k]) for k in s)
    assert not np.array_equal(split_by_group(groups, 0.3, 0.1, seed=2)["test"], s["test"])


def test_split_errors():
    with pytest.raises(ValueError, match="at least 2 groups"):
        split_by_group(["a"] * 5, 0.5)
    with pytest.raises(ValueError, match="test_fraction"):
        split_by_group(["a", "b"], 1.5)


def test_split_by_lists():
    s = split_by_lists(["a", "b", "c", "a"], {"train": ["a", "b"], "test": ["c"]})
    assert s["train"].tolist() == [0, 1, 3] and s["test"].tolist() == [2]
    with pytest.raises(ValueError, match="listed in both"):
        split_by_lists(["a"], {"train": ["a"], "test": ["a"]})
