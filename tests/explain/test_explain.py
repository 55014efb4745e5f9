import csv

import numpy as np
import pytest
import torch

from convitac.data.transforms import prepare
from convitac.deploy.bench import bench, format_bench, write_bench
from convitac.explain.attention import cec_attention_maps
from convitac.explain.gradcam import modality_cams, vit_reshape_transform
from convitac.explain.pca import pca_2d
from convitac.explain.report import explain
from convitac.explain.scores import disc_mask, energy_share, pointing_hit
from convitac.models import create_model


def _model(**kw):
    torch.manual_seed(0)
    return create_model("test_convitac", num_classes=8, vision_frames=2, touch_frames=2, **kw)


def test_scores_on_hand_made_maps():
    mask = np.zeros((8, 8), bool)
    mask[2:4, 2:4] = True
    inside = np.zeros((8, 8))
    inside[3, 3] = 1.0
    outside = np.zeros((8, 8))
    outside[6, 6] = 1.0
    assert energy_share(inside, mask) == 1.0 and pointing_hit(inside, mask)
    assert energy_share(outside, mask) == 0.0 and not pointing_hit(outside, mask)
    assert energy_share(np.ones((8, 8)), mask) == pytest.approx(mask.mean())
    assert energy_share(np.zeros((8, 8)), mask) == 0.0
    d = disc_mask(np.array([3, 5]), 8, 1.0)
    assert d[5, 3] and d[5, 4] and not d[3, 5] and d.sum() == 5


def test_gradcam_shape_sign_and_dependence_on_the_target_class(tiny_data):
    m = _model()
    b = tiny_data.get_batch(np.arange(4))
    v, t = prepare(b["vision"]), prepare(b["touch"])
    cams = modality_cams(m, v, t, target_classes=[0, 0, 0, 0])
    for name, n in (("vision", 2), ("touch", 2)):
        assert cams[name].shape == (4, n, 32, 32)
        assert (cams[name] >= 0).all() and cams[name].max() <= 1 + 1e-6
    other = modality_cams(m, v, t, target_classes=[5, 5, 5, 5])
    assert not np.allclose(cams["vision"], other["vision"], atol=1e-3)
    assert not np.allclose(cams["touch"], other["touch"], atol=1e-3)


def test_vit_reshape_transform_and_attention_maps(tiny_data):
    tok = torch.arange(2 * 16 * 3, dtype=torch.float32).view(2, 16, 3)
    fmap = vit_reshape_transform(tok)
    assert fmap.shape == (2, 3, 4, 4) and fmap[1, 2, 1, 3] == tok[1, 7, 2]
    b = tiny_data.get_batch(np.arange(3))
    v, t = prepare(b["vision"]), prepare(b["touch"])
    att = cec_attention_maps(_model(), v, t)
    assert att["vision"].shape == (3, 32, 32) and att["touch"].shape == (3, 32, 32)
    assert not np.allclose(att["vision"], att["touch"])  # concat keys: one half per modality
    assert cec_attention_maps(_model(conditioning="none"), v, t) is None


def test_pca_explained_variance():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5)) * np.array([10.0, 3.0, 0.1, 0.1, 0.1])
    xy, ratio = pca_2d(x)
    assert xy.shape == (200, 2) and ratio[0] > 0.85 and ratio[0] > ratio[1] > 0.05


def test_explain_writes_pictures_and_scores(tmp_path, tiny_data):
    entries = [("without CEC", _model(conditioning="none")), ("with CEC", _model())]
    res = explain(entries, tiny_data.subset(np.arange(40)), tmp_path, n=3)
    assert len(res["scores"]) == 6
    for f in ("gradcam_vision.png", "gradcam_touch.png", "grid.png", "pca.png", "scores.csv"):
        assert (tmp_path / f).stat().st_size > 0, f
    rows = list(csv.DictReader((tmp_path / "scores.csv").open()))
    keys = {(r["model"], r["map"], r["modality"]) for r in rows}
    assert ("with CEC", "attention", "touch") in keys and (
        "without CEC",
        "gradcam",
        "vision",
    ) in keys
    assert ("without CEC", "attention", "vision") not in keys
    for r in rows:
        assert int(r["n"]) == 40 and 0 <= float(r["energy_in_contact"]) <= 1
        assert 0 <= float(r["pointing_hit_rate"]) <= 1 and 0 < float(r["region_area"]) < 1


def test_bench_runs_on_the_test_model(tmp_path):
    rows = bench("test_convitac", image_size=32, frames=2, batch_size=2, repeats=1, warmup=0)
    assert len(rows) == 4
    by = {(r["cec"], r["precision"]): r for r in rows}
    assert by[True, "fp32"]["frozen_mib"] > 0 == by[False, "fp32"]["frozen_mib"]
    assert by[True, "fp32"]["params_mib"] > by[False, "fp32"]["params_mib"]
    assert all(r["samples_s"] > 0 and r["latency_ms_b1"] > 0 for r in rows)
    assert "paper" in format_bench(rows) and "-16.6%" in format_bench(rows)
    assert write_bench(rows, tmp_path / "b.json").is_file()
    with pytest.raises(ValueError, match="csv or .json"):
        write_bench(rows, tmp_path / "b.txt")


def test_bench_command_takes_its_defaults_from_a_preset(tmp_path, capsys):
    from convitac.cli import main

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("data:\n  image_size: 32\n  vision_frames: 2\nmodel:\n  name: test_convitac\n")
    out = tmp_path / "b.csv"
    args = ["bench", "--config", str(cfg), "--repeats", "1", "--batch-size", "2", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "test_convitac at 32 px, 2+2 frames" in text and out.is_file()
    assert "CEC: E^c on every frame at full size" in text
    # the config's CEC setting is the one measured (the demo preset's cheap CEC)
    cfg.write_text(cfg.read_text() + "  cec_frames: 1\n  cec_image_size: 16\n")
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "CEC: E^c on the last 1 frame(s) at 16 px" in text
    rows = list(csv.DictReader(out.open()))
    assert {(r["cec"], r["cec_frames"], r["cec_image_size"]) for r in rows} == {
        ("True", "1", "16"),
        ("False", "", ""),
    }
