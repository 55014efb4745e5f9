import pytest
import torch

import convitac
from convitac.models import create_model

# Every ConViTac preset and every baseline's small sizes (the published baseline trunks, up to
# two ResNet-50s, are built in test_baselines.py's weight tests only, to keep this suite fast).
PRESETS = [
    n
    for n in convitac.list_models()
    if "convitac" in n or n.startswith("test_") or n.endswith("_micro")
]


def _inputs(b=2, nv=2, nt=2, size=32):
    return torch.randn(b, nv, 3, size, size), torch.randn(b, nt, 3, size, size)


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_builds_and_runs(name):
    size = 32 if name.startswith("test_") else 64
    model = create_model(name, num_classes=3, vision_frames=1, touch_frames=2, img_size=size).eval()
    v, t = _inputs(1, 1, 2, size)
    with torch.no_grad():
        logits = model(v, t)
        feats = model.forward_features(v, t)
    assert logits.shape == (1, 3) and torch.isfinite(logits).all()
    pre = model.forward_head(feats, pre_logits=True)  # the classifier's input (Calandra: its MLP's)
    assert feats.ndim == 2 and pre.ndim == 2 and pre.shape[0] == 1
    touch_only = name.removeprefix("test_").startswith("stam")
    assert set(model.cam_target_layers()) == ({"touch"} if touch_only else {"vision", "touch"})


@pytest.mark.parametrize("fusion", ["add", "concat", "sws"])
@pytest.mark.parametrize("conditioning", ["none", "vision", "touch", "both"])
@pytest.mark.parametrize("frames", [(1, 1), (3, 2)])
def test_shapes_for_every_ablation_axis(fusion, conditioning, frames):
    nv, nt = frames
    model = create_model(
        "test_convitac",
        num_classes=4,
        fusion=fusion,
        conditioning=conditioning,
        vision_frames=nv,
        touch_frames=nt,
    )
    v, t = _inputs(2, nv, nt)
    assert model(v, t).shape == (2, 4)


@pytest.mark.parametrize("cec_tokens", ["patch", "pooled"])
def test_cached_tokens_give_the_same_output(cec_tokens):
    model = create_model(
        "test_convitac", num_classes=4, cec_tokens=cec_tokens, vision_frames=2, touch_frames=2
    ).eval()
    v, t = _inputs()
    tokens = model.contrastive_tokens(v, t)
    expected_len = (2 + 2) * (16 if cec_tokens == "patch" else 1)
    assert tokens.shape == (2, expected_len, 32)
    with torch.no_grad():
        assert torch.allclose(model(v, t), model(v, t, tokens), atol=1e-6)


@pytest.mark.parametrize("conditioning", ["none", "vision", "touch", "both"])
def test_gradients_reach_every_trainable_parameter_and_not_the_frozen_encoder(conditioning):
    torch.manual_seed(0)
    model = create_model(
        "test_convitac",
        num_classes=4,
        fusion="sws",
        conditioning=conditioning,
        vision_frames=2,
        touch_frames=2,
    )
    model.train()
    v, t = _inputs(3)
    loss = torch.nn.functional.cross_entropy(model(v, t), torch.tensor([0, 1, 2]))
    loss.backward()
    trainable = {n: p for n, p in model.named_parameters() if p.requires_grad}
    missing = [n for n, p in trainable.items() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, missing
    for prefix in ("vision_encoder.", "touch_encoder."):
        assert any(n.startswith(prefix) for n in trainable)
    if conditioning != "none":
        frozen = list(model.cec.encoder.parameters())
        assert frozen and all(not p.requires_grad and p.grad is None for p in frozen)
        assert not model.cec.encoder.training


def test_token_grid_pools_a_larger_patch_grid():
    model = create_model(
        "test_convitac", num_classes=2, img_size=64, token_grid=2, vision_frames=2, touch_frames=2
    )
    v, t = _inputs(1, 2, 2, 64)
    assert model.vision_encoder(v).shape == (1, 4, 32)  # 8x8 patches pooled to 2x2 tokens
    with pytest.raises(
        ValueError, match="token_grid 8 exceeds"
    ):  # names the option and a fitting size
        create_model("test_convitac", num_classes=2, img_size=32, token_grid=8)


def test_wrong_frame_count_is_a_clear_error():
    model = create_model("test_convitac", num_classes=2, vision_frames=2)
    with pytest.raises(ValueError, match=r"expected \(B, 2, 3, H, W\)"):
        model(*_inputs(1, 3, 2))


def test_contrastive_encoders_build_offline():
    for name in ("test_vit", "test_dino_vit", "test_resnet"):
        enc = convitac.create_contrastive_encoder(name, img_size=32)
        x = torch.randn(2, 3, 32, 32)
        assert enc(x).shape[0] == 2 and enc.forward_tokens(x).ndim == 3


def test_contrastive_weights_from_a_local_file(tmp_path):
    from safetensors.torch import save_file

    src = convitac.create_contrastive_encoder("test_vit", img_size=32)
    path = tmp_path / "vit.safetensors"
    save_file({k: v.contiguous() for k, v in src.backbone.state_dict().items()}, str(path))
    loaded = convitac.create_contrastive_encoder("test_vit", img_size=32, weights=str(path))
    for k, v in src.backbone.state_dict().items():
        assert torch.equal(loaded.backbone.state_dict()[k], v)
    with pytest.raises(FileNotFoundError, match="no such file"):
        convitac.create_contrastive_encoder(
            "test_vit", img_size=32, weights=str(tmp_path / "absent.pth")
        )
    bad = tmp_path / "bad.safetensors"
    save_file({"nothing": torch.zeros(1)}, str(bad))
    with pytest.raises(ValueError, match="do not fit VisionTransformer: .* missing"):
        convitac.create_contrastive_encoder("test_vit", img_size=32, weights=str(bad))
