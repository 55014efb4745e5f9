"""Modality use: reliance on each stream, gradient norms per encoder, CEC's attention mass."""

import json

import numpy as np
import pytest
import torch

from convitac.config import build_config
from convitac.engine.modality import (
    ModalityView,
    attention_mass,
    derangement,
    encoder_pair,
    grad_norms,
    reliance,
)
from convitac.experiments.demo import QUICK


class Frames:
    """``n`` samples whose touch frames encode the label (brightness 40 * label) and whose camera
    frames are noise: a model that reads touch is right, one that reads vision is at chance."""

    def __init__(self, n=40, classes=4, seed=0):
        g = np.random.default_rng(seed)
        self.y = np.arange(n) % classes
        self.touch = np.repeat((40 * self.y)[:, None, None, None, None], 2, 1) * np.ones(
            (1, 2, 3, 8, 8), np.uint8
        )
        self.vision = g.integers(0, 255, (n, 2, 3, 8, 8)).astype(np.uint8)

    def __len__(self):
        return len(self.y)

    def get_batch(self, idx):
        idx = np.asarray(idx)
        y = torch.as_tensor(self.y[idx])
        return {
            "vision": torch.as_tensor(self.touch[idx] * 0 + self.vision[idx]),
            "touch": torch.as_tensor(self.touch[idx]),
            "labels": {"material": y},
            "index": torch.as_tensor(idx),
        }


class ReadsTouch(torch.nn.Module):
    """Predicts the class from the touch frames' mean brightness (inputs ImageNet-normalised)."""

    def forward(self, v, t, tokens=None):
        raw = t.mean((1, 2, 3, 4))  # the normalised brightness rises with the label
        centres = torch.tensor([-2.0, -1.3, -0.65, 0.05])  # 0, 40, 80, 120 of 255, normalised
        return -((raw[:, None] - centres[None]) ** 2)


def test_derangement_moves_every_sample():
    for n in (2, 3, 17):
        d = derangement(n, seed=n)
        assert sorted(d) == list(range(n)) and all(d[i] != i for i in range(n))


def test_reliance_sees_a_model_that_reads_touch_only():
    ds = Frames()
    rel = reliance(ReadsTouch(), ds, "material", 4)
    assert rel["true"]["accuracy"] == 1.0
    assert rel["vision_swapped"]["accuracy"] == 1.0 and rel["vision_mean"]["accuracy"] == 1.0
    # another sample's touch: right only where the other sample has the same class
    other = derangement(len(ds), 0)
    same = float(np.mean(ds.y[other] == ds.y))
    assert rel["touch_swapped"]["accuracy"] == pytest.approx(same)
    assert rel["touch_mean"]["accuracy"] == pytest.approx(0.25)  # the mean frame: one class
    assert rel["touch_swap_drop"] == pytest.approx(1.0 - same) and rel["vision_swap_drop"] == 0.0


def test_modality_view_changes_only_its_modality():
    ds = Frames()
    src = derangement(len(ds), 1)
    b = ModalityView(ds, "touch", source=src).get_batch(np.arange(5))
    ref = ds.get_batch(np.arange(5))
    assert torch.equal(b["vision"], ref["vision"]) and torch.equal(
        b["labels"]["material"], ref["labels"]["material"]
    )
    assert torch.equal(b["touch"], ds.get_batch(src[:5])["touch"])
    mean = torch.full((2, 3, 8, 8), 7, dtype=torch.uint8)
    m = ModalityView(ds, "vision", mean=mean).get_batch(np.arange(3))
    assert (m["vision"] == 7).all() and torch.equal(m["touch"], ds.get_batch(np.arange(3))["touch"])


def _model(**kw):
    from convitac.models import create_model

    args = dict(num_classes=3, img_size=32, vision_frames=2, touch_frames=2)
    return create_model("test_convitac", **{**args, **kw})


def test_grad_norms_reach_each_encoder_and_their_ratio():
    model = _model(conditioning="none")
    v, t = torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32)
    torch.nn.functional.cross_entropy(model(v, t), torch.tensor([0, 1])).backward()
    pair = encoder_pair(model)
    assert pair == (model.vision_encoder, model.touch_encoder)
    g = grad_norms(pair)
    by_hand = torch.stack([p.grad.norm() for p in model.touch_encoder.parameters()]).norm()
    assert g["grad_norm_touch"] == pytest.approx(float(by_hand), rel=1e-5)
    assert g["grad_ratio_touch_vision"] == pytest.approx(
        g["grad_norm_touch"] / g["grad_norm_vision"]
    )
    from convitac.models import create_model

    cnn = create_model("test_vtfsa", num_classes=3, img_size=32, vision_frames=2, touch_frames=2)
    assert encoder_pair(cnn) == (cnn.vision_trunk, cnn.touch_trunk)


def test_attention_mass_splits_concat_keys_and_is_none_without_them():
    ds = Frames(n=8)
    ds.vision = np.random.default_rng(0).integers(0, 255, (8, 2, 3, 32, 32)).astype(np.uint8)
    ds.touch = np.random.default_rng(1).integers(0, 255, (8, 2, 3, 32, 32)).astype(np.uint8)
    model = _model(conditioning="both", conditioning_source="learned").eval()
    mass = attention_mass(model, ds)
    assert mass["attention_vision"] + mass["attention_touch"] == pytest.approx(1.0)
    with torch.no_grad():  # by hand: the attention weights on the second half of the keys
        b = ds.get_batch(np.arange(8))
        from convitac.data.transforms import prepare

        _, attn = model.forward_features(
            prepare(b["vision"]), prepare(b["touch"]), return_attention=True
        )
    half = attn.shape[-1] // 2
    assert mass["attention_touch"] == pytest.approx(
        float(attn[..., half:].sum(-1).mean()), rel=1e-5
    )
    assert attention_mass(_model(conditioning="none"), ds) is None
    assert (
        attention_mass(_model(conditioning="both", conditioning_source="learned", fusion="add"), ds)
        is None
    )


def test_train_logs_modality_use_and_eval_json_has_reliance(tmp_path):
    from convitac.engine.train import train

    cfg = build_config(
        None,
        {**QUICK, "synthetic.num_samples": 192, "run.progress": False, "train.epochs": 2,
         "model.conditioning_source": "learned", "run.out_dir": str(tmp_path), "run.name": "r"},
    )  # fmt: skip
    res = train(cfg)
    rows = [json.loads(x) for x in (res["run_dir"] / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in rows if "train_loss" in r]
    assert len(epochs) == 2
    for r in epochs:
        assert r["attention_vision"] + r["attention_touch"] == pytest.approx(1.0)
        assert r["grad_ratio_touch_vision"] > 0 and r["grad_norm_touch"] > 0
    report = json.loads((res["run_dir"] / "eval.json").read_text())
    rel = report["reliance"]
    assert rel["true"]["accuracy"] == pytest.approx(report["accuracy"])
    for key in ("touch_swapped", "vision_swapped", "touch_mean", "vision_mean"):
        assert 0 <= rel[key]["accuracy"] <= 1 and 0 <= rel[key]["macro_f1"] <= 1
    from convitac.cli import main

    out = tmp_path / "eval.json"
    assert main(["eval", str(res["run_dir"]), "--out", str(out)]) == 0
    again = json.loads(out.read_text())["reliance"]
    assert again["touch_swapped"] == rel["touch_swapped"]  # eval reproduces train's numbers
