import json

import numpy as np
import pytest

from convitac.config import build_config
from convitac.data import create_dataset
from convitac.data.decode import read_image
from convitac.data.formats import cache as cache_mod
from convitac.data.real import prepare
from convitac.errors import DataError
from tests.data.fixtures import make_objectfolder_benchmark, real_cfg


def _cfg(root, **over):
    return real_cfg("objectfolder_real", root, **{"data.protocol": "benchmark", **over})


def test_round_trip_equals_direct_reading(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    direct = create_dataset(_cfg(root))["train"]
    cfg = _cfg(root)
    out = prepare("objectfolder_real", cfg.data, tmp_path / "cache", progress=False)
    head = json.loads((out / "cache.json").read_text())
    assert (
        head["dataset"] == "objectfolder_real"
        and head["params"]["image_size"] == 16
        and head["root"] == str(root.resolve())
    )
    cfg.data.cache = str(out)
    cached = create_dataset(cfg)["train"]
    assert isinstance(cached.vision, np.memmap)
    assert len(cached) == len(direct)
    for i in range(len(direct)):
        assert np.array_equal(cached.frames("vision")[i], direct[i]["vision"].numpy())
        assert np.array_equal(cached.frames("touch")[i], direct[i]["touch"].numpy())
    path = root / "touch" / "1" / "0.png"
    assert np.array_equal(read_image(path, 16), cached.frames("touch")[0, 0])


def test_second_run_skips_what_is_done(tmp_path, monkeypatch):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    cfg = _cfg(root)
    out = prepare("objectfolder_real", cfg.data, tmp_path / "cache", progress=False)
    calls = []
    real = cache_mod.decode_frames
    monkeypatch.setattr(
        cache_mod,
        "decode_frames",
        lambda frames, size: calls.append(len(frames)) or real(frames, size),
    )
    prepare("objectfolder_real", cfg.data, out, progress=False)
    assert calls == []  # nothing left to decode
    done = json.loads((out / "done.json").read_text())
    (out / "done.json").write_text(json.dumps(done[1:]))  # as if interrupted after the first unit
    before = np.load(out / "touch.npy").copy()
    prepare("objectfolder_real", cfg.data, out, progress=False)
    assert len(calls) == 1 and np.array_equal(np.load(out / "touch.npy"), before)


def test_incomplete_cache_is_rejected(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    out = prepare("objectfolder_real", _cfg(root).data, tmp_path / "cache", progress=False)
    (out / "done.json").write_text("[]")
    with pytest.raises(DataError, match="incomplete"):
        create_dataset(_cfg(root, **{"data.cache": str(out)}))


def test_mismatched_parameters_or_source_are_rejected(tmp_path):
    root = make_objectfolder_benchmark(tmp_path / "DATA_real")
    out = prepare("objectfolder_real", _cfg(root).data, tmp_path / "cache", progress=False)
    with pytest.raises(DataError, match="image_size=16, but 32 is asked"):
        create_dataset(_cfg(root, **{"data.cache": str(out), "data.image_size": 32}))
    with pytest.raises(DataError, match="other data or parameters"):
        prepare(
            "objectfolder_real", _cfg(root, **{"data.image_size": 32}).data, out, progress=False
        )
    with pytest.raises(DataError, match="holds 'objectfolder_real', not 'touch_and_go'"):
        create_dataset(
            build_config(
                None,
                {"data.dataset": "touch_and_go", "data.cache": str(out), "data.image_size": 16},
            )
        )
    with pytest.raises(DataError, match="no prepared cache"):
        create_dataset(_cfg(root, **{"data.cache": str(tmp_path / "nowhere")}))


def test_a_missing_optional_package_names_the_extra(monkeypatch):
    import sys

    from convitac.data.decode import optional_module

    monkeypatch.setitem(sys.modules, "av", None)  # makes `import av` fail as if not installed
    with pytest.raises(DataError, match=r"pip install 'convitac\[video\]'"):
        optional_module("av", "video", "decoding videos")
