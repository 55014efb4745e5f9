"""The six baselines: the shared contract, gradients, each one's defining structure, weights."""

import pytest
import torch
import torch.nn.functional as F

from convitac.models import create_model
from convitac.models.baselines import BASELINES, SSL_BASELINES, ResNetTrunk
from convitac.models.baselines.vtfsa import SelfAttention2d
from convitac.models.weights import load_backbone_weights
from convitac.registry import MODELS

KW = dict(num_classes=3, img_size=32, vision_frames=2, touch_frames=2)


def _batch(b=4, n=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, size, size, generator=g), torch.randn(
        b, n, 3, size, size, generator=g
    )


def _view(x, modality):
    return (x - 0.5) / 0.25


@pytest.mark.parametrize("name", BASELINES)
def test_every_baseline_has_three_sizes_and_the_model_contract(name):
    for n in (name, f"{name}_micro", f"test_{name}"):
        assert n in MODELS
    torch.manual_seed(0)
    model = create_model(f"test_{name}", **KW).eval()
    v, t = _batch()
    feats = model.forward_features(v, t)
    assert feats.ndim == 2 and feats.shape[0] == 4
    logits = model(v, t)
    assert logits.shape == (4, 3)
    assert torch.allclose(model.forward_head(feats), logits, atol=1e-6)
    layers = model.cam_target_layers()
    assert "touch" in layers and all(isinstance(m, torch.nn.Module) for m in layers.values())
    assert model.cec is None and model.weights_report()  # every trunk says where it came from
    assert all(r == {"init": "random"} for r in model.weights_report().values())


@pytest.mark.parametrize("name", ["stam", "vtfsa", "calandra"])
def test_supervised_gradients_reach_every_parameter(name):
    torch.manual_seed(0)
    model = create_model(f"test_{name}", **dict(KW, img_size=64))  # 2x2 maps: attention has choices
    for m in model.modules():  # timm zero-initialises each block's last BN: no gradient inside yet
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.ones_(m.weight)
    v, t = _batch(size=64)
    F.cross_entropy(model(v, t), torch.tensor([0, 1, 2, 0])).backward()
    if name == "vtfsa":  # gamma starts at 0, so q/k/v get gradients only after gamma moves
        model.attention.gamma.data.fill_(0.5)
        model.zero_grad()
        F.cross_entropy(model(v, t), torch.tensor([0, 1, 2, 0])).backward()
    top = max(float(p.grad.abs().max()) for p in model.parameters() if p.grad is not None)
    missing = [
        n
        for n, p in model.named_parameters()
        if p.requires_grad and (p.grad is None or float(p.grad.abs().max()) < 1e-6 * top)
    ]
    # SAGAN's key bias adds q_i.b to every score of row i: the softmax cancels it, by construction.
    assert missing == (["attention.k.bias"] if name == "vtfsa" else [])


@pytest.mark.parametrize("name", SSL_BASELINES)
def test_ssl_loss_reaches_both_encoders_and_heads(name):
    torch.manual_seed(0)
    model = create_model(f"test_{name}", **KW, pretraining=True, num_samples=16)
    for m in model.modules():  # timm zero-initialises each block's last BN
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.ones_(m.weight)
    v, t = _batch()
    loss, _ = model.ssl_loss(v[:, 0].sigmoid(), t[:, 0].sigmoid(), torch.arange(4), _view)
    assert torch.isfinite(loss)
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    for prefix in ("vision_trunk.", "touch_trunk."):
        assert any(
            g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith(prefix)
        )
    assert all(
        g is None for n, g in grads.items() if n.startswith("head.")
    )  # the probe is not trained here
    # Without pretraining the model has no heads, bank or momentum copy: only trunks + probe.
    plain = create_model(f"test_{name}", **KW)
    assert {k.split(".")[0] for k in plain.state_dict()} == {"vision_trunk", "touch_trunk", "head"}


def test_mvitac_key_encoder_starts_as_a_copy_and_follows_the_ema():
    torch.manual_seed(0)
    model = create_model("test_mvitac", **KW, pretraining=True, num_samples=8, momentum=0.9)
    online = dict(model.vision_trunk.named_parameters())
    key = dict(model.key["vision"].named_parameters())
    assert all(torch.equal(online[n], key[n]) for n in online)
    assert not any(p.requires_grad for p in model.key.parameters())
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(1.0)
    before = {n: p.clone() for n, p in model.key["heads"].named_parameters()}
    model.momentum_update()
    for n, p in model.key["heads"].named_parameters():  # the inter heads follow too
        q = dict(model.heads.named_parameters())[n]
        assert torch.allclose(p, 0.9 * before[n] + 0.1 * q, atol=1e-6)


def test_probe_features_pick_what_the_head_reads():
    torch.manual_seed(0)
    v, t = _batch()
    cat = create_model("test_ssvtp", **KW)
    touch = create_model("test_ssvtp", **KW, probe_features="touch")
    touch.load_state_dict(
        {k: w for k, w in cat.state_dict().items() if not k.startswith("head.")}, strict=False
    )
    assert cat.forward_features(v, t).shape[1] == 2 * touch.forward_features(v, t).shape[1]
    assert torch.allclose(
        cat.forward_features(v, t)[:, touch.feat_dim :], touch.forward_features(v, t)
    )
    v2 = v + 1.0
    assert torch.allclose(
        touch.forward_features(v2, t), touch.forward_features(v, t)
    )  # vision unused
    with pytest.raises(ValueError, match="probe_features"):
        create_model("test_ssvtp", **KW, probe_features="both")


def test_stam_attention_weights_are_softmaxes_and_vision_is_ignored():
    torch.manual_seed(0)
    model = create_model("test_stam", **KW).eval()
    v, t = _batch()
    feats, spatial, temporal = model.attend(t)
    assert torch.allclose(spatial.sum(-1), torch.ones(4, 2), atol=1e-5)
    assert torch.allclose(temporal.sum(-1), torch.ones(4), atol=1e-5)
    assert torch.allclose(model(v, t), model(v * 3 + 1, t))
    # Reference: the feature is sum_n w_n * sum_p a_np * map_np.
    maps = model.touch_trunk(t.flatten(0, 1)).flatten(2).unflatten(0, (4, 2))  # (B, N, C, P)
    ref = torch.einsum("bn,bncp,bnp->bc", temporal, maps, spatial)
    assert torch.allclose(feats, ref, atol=1e-5)


def test_vtfsa_pairs_every_visual_cell_with_every_tactile_cell():
    torch.manual_seed(0)
    model = create_model("test_vtfsa", **dict(KW, img_size=64)).eval()
    v, t = _batch(size=64)
    pairs = model.pair_map(v, t)  # (B, 2C, Pv, Pt)
    fv = model.vision_trunk(v[:, -1]).flatten(2)
    ft = model.touch_trunk(t[:, -1]).flatten(2)
    c, p = fv.shape[1], fv.shape[2]
    assert pairs.shape == (4, 2 * c, p, p) and p == 4
    for i in range(p):
        for j in range(p):
            assert torch.equal(pairs[:, :c, i, j], fv[:, :, i])
            assert torch.equal(pairs[:, c:, i, j], ft[:, :, j])


def test_sagan_self_attention_matches_its_definition():
    torch.manual_seed(0)
    att = SelfAttention2d(16)
    x = torch.randn(2, 16, 3, 3)
    assert torch.equal(att(x), x)  # gamma = 0 at init: the identity
    att.gamma.data.fill_(0.7)
    q, k, v = att.q(x).flatten(2), att.k(x).flatten(2), att.v(x).flatten(2)  # (B, c, N)
    out = torch.empty_like(v)
    for b in range(2):
        a = torch.softmax(q[b].T @ k[b], dim=-1)  # (N, N): query position i, key position j
        out[b] = v[b] @ a.T
    assert torch.allclose(att(x), 0.7 * out.view_as(x) + x, atol=1e-5)


def test_calandra_towers_are_shared_across_frames_and_counts_are_checked():
    torch.manual_seed(0)
    model = create_model("test_calandra", **KW).eval()
    v, t = _batch()
    f = model.forward_features(v, t)
    c = model.vision_trunk.num_features
    swapped = model.forward_features(v, t.flip(1))  # swap GelSight A and B
    assert torch.allclose(swapped[:, 2 * c : 3 * c], f[:, 3 * c :], atol=1e-5)
    assert torch.allclose(swapped[:, 3 * c :], f[:, 2 * c : 3 * c], atol=1e-5)
    with pytest.raises(ValueError, match="2\\+2 frames"):
        model(v, t[:, :1])


# --- pretrained weights in the published layouts ----------------------------------------------
def test_torchvision_resnet18_layout_loads_strictly(tmp_path):
    tv = pytest.importorskip("torchvision.models")
    state = tv.resnet18(num_classes=1000).state_dict()  # the released keys, fc included
    torch.save(state, tmp_path / "resnet18.pth")
    trunk = ResNetTrunk("resnet18", weights=str(tmp_path / "resnet18.pth"))
    own = trunk.net.state_dict()
    assert all(torch.equal(own[k], state[k]) for k in own)
    report = trunk.weights_report
    assert report["dropped"] == ["fc.bias", "fc.weight"] and len(report["sha256"]) == 64
    del state["layer4.1.bn2.running_mean"]
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(
        ValueError, match="1 missing.*layer4.1.bn2.running_mean.*1 unexpected.*extra.weight"
    ):
        ResNetTrunk("resnet18", weights=str(tmp_path / "bad.pth"))
    with pytest.raises(FileNotFoundError, match="absent.pth"):
        ResNetTrunk("resnet18", weights=str(tmp_path / "absent.pth"))


def test_a_baseline_records_its_weights_file(tmp_path):
    torch.manual_seed(0)
    donor = create_model("test_stam", **KW)
    torch.save(
        {"state_dict": {f"module.{k}": v for k, v in donor.touch_trunk.net.state_dict().items()}},
        tmp_path / "w.pth",
    )
    model = create_model("test_stam", **KW, touch_weights=str(tmp_path / "w.pth"))
    assert model.weights_report()["touch_trunk"]["file"].endswith("w.pth")
    x = torch.randn(2, 3, 32, 32)
    assert torch.allclose(model.touch_trunk.eval()(x), donor.touch_trunk.eval()(x))


def _vit_s16_state(class_token=True):
    """A ViT-S/16 state dict with the released DINO/timm keys and shapes (built, not downloaded)."""
    import timm

    net = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0)
    state = net.state_dict()
    assert state["pos_embed"].shape == (1, 197, 384) and state["cls_token"].shape == (1, 1, 384)
    return state


def test_dino_vit_s16_release_loads_strictly_and_resamples_position_embeddings(tmp_path):
    from convitac.models import create_contrastive_encoder

    state = _vit_s16_state()
    torch.save(state, tmp_path / "dino_deitsmall16_pretrain.pth")  # the release: bare keys
    enc = create_contrastive_encoder(
        "dino_vit_s16", img_size=64, weights=str(tmp_path / "dino_deitsmall16_pretrain.pth")
    )
    own = enc.backbone.state_dict()
    assert torch.equal(own["blocks.11.attn.qkv.weight"], state["blocks.11.attn.qkv.weight"])
    assert torch.equal(own["cls_token"], state["cls_token"])
    assert own["pos_embed"].shape == (1, 1 + 16, 384)
    assert enc.backbone.weights_report["pos_embed_resampled"] == "(1, 197, 384) -> (1, 17, 384)"
    # The full training checkpoint nests the teacher under "teacher" with "backbone." prefixes.
    full = {"teacher": {f"backbone.{k}": v for k, v in state.items()}, "epoch": 100}
    torch.save(full, tmp_path / "dino_full.pth")
    enc2 = create_contrastive_encoder(
        "dino_vit_s16", img_size=224, weights=str(tmp_path / "dino_full.pth")
    )
    assert torch.equal(enc2.backbone.state_dict()["pos_embed"], state["pos_embed"])
    # A ViT without a class token takes the patch tokens' weights and position rows; the class
    # token and its row are dropped, and the report says so.
    plain = create_contrastive_encoder(
        "vit_small", img_size=224, weights=str(tmp_path / "dino_deitsmall16_pretrain.pth")
    )
    assert torch.equal(plain.backbone.state_dict()["pos_embed"], state["pos_embed"][:, 1:])
    assert "cls_token" in plain.backbone.weights_report["dropped"]


def test_timm_imagenet_vit_layout_drops_the_classifier(tmp_path):
    import timm
    from safetensors.torch import save_file

    from convitac.models import create_contrastive_encoder

    net = timm.create_model("vit_small_patch16_224", pretrained=False)  # with its 1000-way head
    save_file(
        {k: v.contiguous() for k, v in net.state_dict().items()},
        str(tmp_path / "model.safetensors"),
    )
    enc = create_contrastive_encoder(
        "dino_vit_s16", img_size=224, weights=str(tmp_path / "model.safetensors")
    )
    assert enc.backbone.weights_report["dropped"] == ["head.bias", "head.weight"]


def test_load_backbone_weights_rejects_a_wrong_shape(tmp_path):
    trunk = ResNetTrunk("resnet18", widths=(8, 8, 16, 16), layers=(1, 1, 1, 1))
    other = ResNetTrunk("resnet18", widths=(8, 8, 16, 32), layers=(1, 1, 1, 1))
    torch.save(other.net.state_dict(), tmp_path / "o.pth")
    with pytest.raises(ValueError, match="of another shape"):
        load_backbone_weights(trunk.net, tmp_path / "o.pth")


@pytest.mark.parametrize("name", BASELINES)
def test_a_baseline_refuses_an_argument_it_would_ignore(name):
    # ResNet baselines have no patch size: before, patch_size was swallowed by **data unused
    with pytest.raises(ValueError, match=f"'test_{name}' takes no argument 'patch_size'"):
        create_model(f"test_{name}", patch_size=8, **KW)
    with pytest.raises(ValueError, match="its arguments: .*vision_weights"):
        create_model(f"{name}_micro", depth=2, **KW)
    create_model(f"test_{name}", arch="resnet18", **KW)  # its own arguments still pass
