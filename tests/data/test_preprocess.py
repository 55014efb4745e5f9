"""Sensor preprocessing: background subtraction and dataset statistics, written from their formulas,
and the promise that a model's export applies exactly what its training did."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

import convitac
from convitac.cli import main
from convitac.config import build_config
from convitac.data import create_dataset
from convitac.data.formats.cache import load_cache
from convitac.data.preprocess import Preprocess, cache_stats, from_config
from convitac.data.transforms import MEAN, STD
from convitac.engine.train import train
from convitac.errors import UserError
from tests.engine.test_engine import TINY


def _frames(seed: int, shape=(2, 3, 3, 8, 8)) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8))


def test_first_frame_background_follows_the_formula():
    x = _frames(0)
    pre = Preprocess("first")
    f = x.double().numpy()
    ref = np.clip((f - f[:, :1]) / 255.0 + 0.5, 0, 1)  # (frame - background)/255 + 0.5
    np.testing.assert_allclose(pre.unit(x, "touch").numpy(), ref, atol=1e-6)
    # vision is never background-subtracted; normalisation is ImageNet's by default
    np.testing.assert_allclose(pre.unit(x, "vision").numpy(), f / 255.0, atol=1e-6)
    out = pre(x, "vision").numpy()
    ref_v = (f / 255.0 - np.array(MEAN)[:, None, None]) / np.array(STD)[:, None, None]
    np.testing.assert_allclose(out, ref_v, atol=1e-5)


def test_file_background_is_one_image_for_every_sample_and_its_size_is_checked(tmp_path):
    bg = np.random.default_rng(1).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    Image.fromarray(bg).save(tmp_path / "bg.png")
    data = build_config(None, {"data.background": str(tmp_path / "bg.png")}).data
    train_rows = [{"touch": _frames(2)[0]}]
    pre = from_config(data, train_rows)
    x = _frames(3)
    ref = np.clip((x.double().numpy() - bg.transpose(2, 0, 1)) / 255.0 + 0.5, 0, 1)
    np.testing.assert_allclose(pre.unit(x, "touch").numpy(), ref, atol=1e-6)
    with pytest.raises(UserError, match="background is"):
        pre.unit(_frames(4, (1, 2, 3, 16, 16)), "touch")


def test_dataset_statistics_are_the_channel_moments_of_the_training_split():
    rows = [{"vision": _frames(i)[0], "touch": _frames(10 + i)[0]} for i in range(5)]
    data = build_config(None, {"data.normalize": "dataset", "data.background": "first"}).data
    pre = from_config(data, rows)
    t = np.stack([r["touch"].double().numpy() for r in rows])  # (5, 3, 3, 8, 8)
    t = np.clip((t - t[:, :1]) / 255 + 0.5, 0, 1)
    v = np.stack([r["vision"].double().numpy() for r in rows]) / 255
    for name, arr in (("vision", v), ("touch", t)):
        mean = arr.mean(axis=(0, 1, 3, 4))
        std = arr.std(axis=(0, 1, 3, 4))
        np.testing.assert_allclose(pre.get_buffer(f"{name}_mean").numpy(), mean, atol=1e-5)
        np.testing.assert_allclose(pre.get_buffer(f"{name}_std").numpy(), std, atol=1e-5)
    assert pre.stats_source == "training split, 5 samples"
    # normalised training touch frames have zero mean and unit deviation per channel
    z = torch.stack([pre(r["touch"], "touch") for r in rows]).double()
    np.testing.assert_allclose(z.mean(dim=(0, 1, 3, 4)).numpy(), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(dim=(0, 1, 3, 4), unbiased=False).numpy(), 1, atol=1e-4)


def _png_entries(tmp_path, seed, split_of):
    """Six samples of random 8 px PNG frames (one camera, one touch frame) as index entries."""
    from convitac.data.formats.index import Entry, Frame

    rng = np.random.default_rng(seed)
    entries = []
    for i in range(6):
        paths = []
        for k in range(2):
            p = tmp_path / "src" / f"{i}_{k}.png"
            p.parent.mkdir(exist_ok=True)
            Image.fromarray(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)).save(p)
            paths.append(Frame("file", p))
        meta = {"object_id": str(i)} | ({"split": split_of(i)} if split_of(i) else {})
        entries.append(Entry(str(i), paths[:1], paths[1:], {"material": i % 2}, meta))
    return entries


def test_prepare_stores_statistics_with_the_cache_and_training_uses_them(tmp_path):
    from convitac.data.formats.cache import prepare_cache

    entries = _png_entries(tmp_path, 0, lambda i: "test" if i >= 4 else "train")
    out = prepare_cache(entries, tmp_path / "cache", "demo", tmp_path, 8, {}, progress=False)
    record = json.loads((out / "stats.json").read_text())
    assert "published train split, 4 samples" in record["source"]
    ds, split = load_cache(out)
    train_rows = [ds[i] for i in range(6) if split[i] == "train"]
    v = np.stack([np.asarray(r["vision"], dtype=np.float64) for r in train_rows]) / 255
    np.testing.assert_allclose(
        record["modes"]["none"]["vision"][0], v.mean(axis=(0, 1, 3, 4)), atol=1e-6
    )
    stats, source = cache_stats(out, "none")
    data = build_config(None, {"data.normalize": "dataset", "data.cache": str(out)}).data
    pre = from_config(data, train_rows[:1])  # the cache's numbers, not this one sample's
    assert pre.stats_source == source
    np.testing.assert_allclose(pre.get_buffer("vision_mean").numpy(), stats["vision"][0], atol=1e-6)


@pytest.fixture(scope="module")
def trained_with_background(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bg")
    over = {
        **TINY,
        "run.out_dir": str(tmp),
        "run.name": "bg",
        "model.conditioning": "none",
        "train.epochs": 1,
        "data.background": "first",
        "data.normalize": "dataset",
    }
    cfg = build_config(None, over)
    return cfg, train(cfg)


def test_predict_on_an_export_trained_with_background_subtraction_gives_training_logits(
    trained_with_background,
):
    cfg, res = trained_with_background
    export = res["run_dir"] / "export"
    spec = json.loads((export / "config.json").read_text())
    assert spec["input"]["preprocess"]["background"] == "first"
    splits = create_dataset(cfg)
    test = splits["test"]
    batch = [test[i] for i in range(4)]
    vision = torch.stack([torch.as_tensor(b["vision"]) for b in batch])
    touch = torch.stack([torch.as_tensor(b["touch"]) for b in batch])
    # the training-time pipeline, rebuilt from the config and the training split
    model = convitac.load_model(export).eval()
    pre = from_config(cfg.data, splits["train"])
    with torch.no_grad():
        ref = model(
            pre.norm(pre.unit(vision, "vision"), "vision"),
            pre.norm(pre.unit(touch, "touch"), "touch"),
        )
        # and without the background the logits differ: the test can tell the two apart
        plain = model(
            pre.norm(vision.float() / 255, "vision"), pre.norm(touch.float() / 255, "touch")
        )
    assert not torch.allclose(ref, plain, atol=1e-3)
    predictor = convitac.Predictor.from_pretrained(export)
    got = [predictor(vision[i].numpy(), touch[i].numpy(), top_k=1) for i in range(4)]
    probs = torch.softmax(ref.float(), dim=1)
    for i, p in enumerate(got):
        assert p.label == int(probs[i].argmax())
        assert p.probability == pytest.approx(float(probs[i].max()), abs=1e-5)
    # eval of the export reproduces the run's own test numbers
    out = res["run_dir"].parent / "eval.json"
    assert main(["eval", str(export), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["accuracy"] == pytest.approx(res["test"]["accuracy"])


def test_the_export_states_the_statistics_the_model_applies(trained_with_background):
    from convitac.data.transforms import MEAN

    _, res = trained_with_background
    spec = json.loads((res["run_dir"] / "export" / "config.json").read_text())
    stats = spec["input"]["preprocess"]["stats"]
    assert spec["input"]["mean"] == {m: stats[m][0] for m in ("vision", "touch")}
    assert spec["input"]["std"] == {m: stats[m][1] for m in ("vision", "touch")}
    assert spec["input"]["mean"]["vision"] != list(MEAN)  # not ImageNet's, as the card said
    card = (res["run_dir"] / "export" / "README.md").read_text()
    assert str(stats["vision"][0][0])[:6] in card


def test_statistics_of_a_cache_without_a_published_split_are_not_used(tmp_path):
    from convitac.data.formats.cache import prepare_cache

    entries = _png_entries(tmp_path, 1, lambda i: None)  # no published split
    out = prepare_cache(entries, tmp_path / "cache", "demo", tmp_path, 8, {}, progress=False)
    assert "no published split" in json.loads((out / "stats.json").read_text())["source"]
    assert cache_stats(out, "none") is None  # measured on every sample, val and test included
    ds, _ = load_cache(out)
    train_rows = [ds[i] for i in range(3)]
    data = build_config(None, {"data.normalize": "dataset", "data.cache": str(out)}).data
    pre = from_config(data, train_rows)
    assert pre.stats_source == "training split, 3 samples"
