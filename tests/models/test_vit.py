"""convitac's own ViT against timm's ``VisionTransformer``: the same keys, the same weights for
a seed, the same outputs and gradients, bit for bit (its docstring says why it exists)."""

import pytest
import torch

from convitac.models.vit import VisionTransformer, create_vit, resample_pos_embed

timm = pytest.importorskip("timm")

LAYOUTS = [
    # ConViTac's frame encoder: no class token, drop path on
    dict(
        img_size=32,
        patch_size=8,
        embed_dim=32,
        depth=2,
        num_heads=2,
        class_token=False,
        drop_path_rate=0.2,
        drop_rate=0.1,
    ),  # fmt: skip
    # the dino_vit contrastive encoder: a class token
    dict(img_size=32, patch_size=16, embed_dim=48, depth=1, num_heads=3, class_token=True),
]


def _pair(kw, seed=0):
    common = dict(num_classes=0, global_pool="avg", fc_norm=False, **kw)
    torch.manual_seed(seed)
    ours = VisionTransformer(**common)
    torch.manual_seed(seed)
    theirs = timm.models.vision_transformer.VisionTransformer(**common)
    return ours, theirs


@pytest.mark.parametrize("kw", LAYOUTS)
def test_a_seed_gives_timms_weights_and_keys(kw):
    ours, theirs = _pair(kw, seed=3)
    a, b = ours.state_dict(), theirs.state_dict()
    assert list(a) == list(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert ours.num_prefix_tokens == theirs.num_prefix_tokens
    assert ours.patch_embed.grid_size == theirs.patch_embed.grid_size
    assert [n for n, _ in ours.named_parameters()] == [n for n, _ in theirs.named_parameters()]


@pytest.mark.parametrize("kw", LAYOUTS)
@pytest.mark.parametrize("fused", [True, False])
def test_outputs_and_gradients_are_timms_in_eval_and_training(kw, fused):
    ours, theirs = _pair(kw)
    for m in (ours, theirs):
        for block in m.blocks:
            block.attn.fused_attn = fused
    x = torch.randn(4, 3, kw["img_size"], kw["img_size"])
    for train in (False, True):
        ours.train(train)
        theirs.train(train)
        outs = []
        for m in (ours, theirs):
            torch.manual_seed(7)  # drop path draws the same masks
            xi = x.clone().requires_grad_(True)
            y = m.forward_features(xi)
            (y.square().sum() + m(xi).sum()).backward()
            outs.append((y.detach(), xi.grad, [p.grad.clone() for p in m.parameters()]))
            m.zero_grad()
        (ya, ga, pa), (yb, gb, pb) = outs
        assert torch.equal(ya, yb) and torch.equal(ga, gb)
        assert all(torch.equal(p, q) for p, q in zip(pa, pb, strict=True))


def test_the_registered_layouts_build_as_timm_create_model_does():
    kw = dict(num_classes=0, img_size=32, global_pool="avg", fc_norm=False, class_token=False,
              embed_dim=96, depth=2, num_heads=3)  # fmt: skip
    torch.manual_seed(1)
    ours = create_vit("vit_tiny_patch16_224", **kw)
    torch.manual_seed(1)
    theirs = timm.create_model("vit_tiny_patch16_224", pretrained=False, **kw)
    assert isinstance(ours, VisionTransformer)
    a, b = ours.state_dict(), theirs.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    # a layout or an argument this class does not cover is timm's own model
    other = create_vit("vit_base_patch32_224", img_size=32, num_classes=0, depth=1)
    assert type(other).__module__.startswith("timm.")
    assert type(create_vit("vit_tiny_patch16_224", **kw, qk_norm=True)).__module__.startswith(
        "timm."
    )


@pytest.mark.parametrize("prefix", [0, 1])
def test_position_tables_resample_as_timms(prefix):
    from timm.layers import resample_abs_pos_embed

    table = torch.randn(1, prefix + 14 * 14, 24)
    for grid in (4, 7, 20):
        ours = resample_pos_embed(table, grid, prefix)
        theirs = resample_abs_pos_embed(table, new_size=(grid, grid), num_prefix_tokens=prefix)
        assert torch.equal(ours, theirs)
