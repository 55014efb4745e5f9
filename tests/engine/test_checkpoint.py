import pickle

import pytest
import torch

from convitac.engine.checkpoint import (
    atomic_save,
    export_model,
    filter_state_dict,
    load_checkpoint,
    load_encoder,
    load_model,
    save_encoder,
)
from convitac.models import create_contrastive_encoder, create_model


def _spec(enc):
    kwargs = dict(num_classes=3, img_size=32, vision_frames=2, touch_frames=2, conditioning="both")
    return {
        "name": "test_convitac",
        "kwargs": kwargs,
        "contrastive": enc.config,
        "task": "material",
        "num_classes": 3,
    }


def test_export_round_trip_gives_identical_logits(tmp_path):
    enc = create_contrastive_encoder("test_vit", img_size=32)
    spec = _spec(enc)
    model = create_model("test_convitac", **spec["kwargs"], contrastive_encoder=enc).eval()
    out = export_model(model, spec, tmp_path / "export")
    assert (out / "model.safetensors").is_file() and (out / "config.json").is_file()
    back = load_model(out)
    v, t = torch.randn(2, 2, 3, 32, 32), torch.randn(2, 2, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(model(v, t), back(v, t))


def test_training_checkpoint_loads_with_weights_only(tmp_path):
    model = create_model("test_convitac", num_classes=3, conditioning="none")
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(1, 3, 3, 32, 32), torch.randn(1, 3, 3, 32, 32)).sum().backward()
    opt.step()
    from convitac.engine.checkpoint import rng_state

    spec = {
        "name": "test_convitac",
        "kwargs": {"num_classes": 3, "conditioning": "none"},
        "contrastive": None,
        "task": "material",
        "num_classes": 3,
    }
    path = atomic_save(
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": 1,
            "step_in_epoch": 4,
            "rng": rng_state(),
            "spec": spec,
        },
        tmp_path / "c.ckpt",
    )
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed away
    ckpt = load_checkpoint(path)
    assert ckpt["epoch"] == 1 and ckpt["step_in_epoch"] == 4
    assert isinstance(load_model(path), torch.nn.Module)


def test_untrusted_pickle_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.ckpt"
    path.write_bytes(pickle.dumps({"model": Evil()}))
    with pytest.raises(ValueError, match="evil.ckpt"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "absent.ckpt")


def test_filter_state_dict_strips_prefixes_and_reports_mismatch():
    model = torch.nn.Linear(2, 2)
    wrapped = {f"module.{k}": v for k, v in model.state_dict().items()}
    assert set(filter_state_dict(wrapped, model)) == {"weight", "bias"}
    with pytest.raises(ValueError, match=r"missing \['bias'\], unexpected \['extra'\]"):
        filter_state_dict({"weight": model.weight, "extra": model.bias}, model)


def test_encoder_save_and_load(tmp_path):
    enc = create_contrastive_encoder("test_resnet", img_size=32)
    path = save_encoder(enc, tmp_path / "contrastive_encoder.safetensors")
    back = load_encoder(tmp_path)
    for k, v in enc.state_dict().items():
        assert torch.equal(back.state_dict()[k], v)
    assert path.with_suffix(".json").is_file()
    with pytest.raises(FileNotFoundError, match="written by `convitac pretrain`"):
        load_encoder(tmp_path / "nothing.safetensors")
