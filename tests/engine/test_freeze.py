"""``--model.freeze_touch``: the touch encoder's frame weights leave training bit for bit as they
entered it, while the rest of the model trains."""

import copy

import torch
from safetensors.torch import load_file

import convitac.engine.train as engine_train
from convitac.config import DEMO_QUICK, build_config
from convitac.engine.train import train

TINY = {
    **DEMO_QUICK,
    "synthetic.num_samples": 128,
    "model.conditioning": "none",
    "train.epochs": 2,
    "train.batch_size": 16,
    "train.lr": 0.01,  # large steps: a weight that may move does move
    "run.progress": "false",
    "run.precision": "32-true",
}


def _train_capturing_init(tmp_path, monkeypatch, freeze: bool):
    """Train, keeping a copy of the model's weights as ``train`` built them."""
    initial: dict[str, torch.Tensor] = {}
    build = engine_train.create_model

    def capture(*args, **kwargs):
        model = build(*args, **kwargs)
        initial.update(copy.deepcopy(model.state_dict()))
        return model

    monkeypatch.setattr(engine_train, "create_model", capture)
    name = "frozen" if freeze else "free"
    cfg = build_config(None, {**TINY, "model.freeze_touch": str(freeze).lower(),
                              "run.out_dir": str(tmp_path), "run.name": name})  # fmt: skip
    res = train(cfg)
    return initial, load_file(res["run_dir"] / "export" / "model.safetensors")


def test_freeze_touch_leaves_the_touch_weights_bit_identical(tmp_path, monkeypatch):
    initial, final = _train_capturing_init(tmp_path, monkeypatch, freeze=True)
    frames = [k for k in final if k.startswith("touch_encoder.frames.")]
    assert frames, sorted(final)[:5]
    for k in frames:
        assert torch.equal(final[k], initial[k]), f"{k} changed under freeze_touch"
    # and the rest trained: the vision encoder and the touch encoder's own projection moved
    moved = [k for k in final if not k.startswith("touch_encoder.frames.")
             and not torch.equal(final[k], initial[k])]  # fmt: skip
    assert any(k.startswith("vision_encoder.frames.") for k in moved)
    assert any(k.startswith("touch_encoder.proj") for k in moved)


def test_without_freeze_touch_the_same_weights_move(tmp_path, monkeypatch):
    """The check above can fail: unfrozen, the same run changes the touch frame weights."""
    initial, final = _train_capturing_init(tmp_path, monkeypatch, freeze=False)
    frames = [k for k in final if k.startswith("touch_encoder.frames.")]
    assert any(not torch.equal(final[k], initial[k]) for k in frames)
