"""Tactile foundation encoders (Sparsh, T3, TVL) from files in their exact layouts: strict loads,
the layout's own output against a reference forward written from the layout's description, a
wrong layout named, and each one training as ConViTac's touch encoder."""

import argparse
import math

import pytest
import torch
import torch.nn.functional as F

from convitac.errors import UserError
from convitac.models.tactile import load_touch_encoder

D, DEPTH, PATCH, IMG = 128, 2, 16, 64  # 2 heads of 64
HEADS = D // 64


def _blocks(sd, prefix="", ls=False):
    g = torch.Generator().manual_seed(3)

    def r(*shape, scale=0.05):
        return torch.randn(*shape, generator=g) * scale

    for i in range(DEPTH):
        b = f"{prefix}blocks.{i}."
        sd[b + "norm1.weight"], sd[b + "norm1.bias"] = 1 + r(D), r(D)
        sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"] = r(3 * D, D), r(3 * D)
        sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"] = r(D, D), r(D)
        sd[b + "norm2.weight"], sd[b + "norm2.bias"] = 1 + r(D), r(D)
        sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"] = r(4 * D, D), r(4 * D)
        sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"] = r(D, 4 * D), r(D)
        if ls:
            sd[b + "ls1.gamma"], sd[b + "ls2.gamma"] = 1 + r(D), 1 + r(D)
    return r


def _ref_blocks(x, sd, prefix="", ls=False):
    """A ViT block stack written from its equations: pre-norm attention and MLP, residuals."""
    for i in range(DEPTH):
        b = f"{prefix}blocks.{i}."
        h = F.layer_norm(x, (D,), sd[b + "norm1.weight"], sd[b + "norm1.bias"], eps=1e-6)
        qkv = F.linear(h, sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"])
        q, k, v = qkv.view(*x.shape[:2], 3, HEADS, D // HEADS).permute(2, 0, 3, 1, 4)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(D // HEADS), -1) @ v
        a = F.linear(
            a.transpose(1, 2).reshape(x.shape), sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"]
        )
        x = x + (a * sd[b + "ls1.gamma"] if ls else a)
        h = F.layer_norm(x, (D,), sd[b + "norm2.weight"], sd[b + "norm2.bias"], eps=1e-6)
        m = F.linear(F.gelu(F.linear(h, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"])),
                     sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"])  # fmt: skip
        x = x + (m * sd[b + "ls2.gamma"] if ls else m)
    return x


def _patches(x, sd, prefix=""):
    p = F.conv2d(
        x,
        sd[prefix + "patch_embed.proj.weight"],
        sd[prefix + "patch_embed.proj.bias"],
        stride=PATCH,
    )
    return p.flatten(2).transpose(1, 2)  # (B, P, D), row-major


def sparsh_file(tmp_path):
    from safetensors.torch import save_file

    sd = {}
    r = _blocks(sd, ls=True)
    sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"] = r(D, 6, PATCH, PATCH), r(D)
    sd["register_tokens"] = r(1, 1, D, scale=0.5)
    nb = D // 4
    sd["pos_embed.frequency_bands"] = torch.stack([10000 ** -torch.linspace(0, 1, nb + 1)[:-1]] * 2)
    sd["norm.weight"], sd["norm.bias"] = 1 + r(D), r(D)
    path = tmp_path / "dinov2_vits.safetensors"
    save_file(sd, str(path))
    return path, sd


def test_sparsh_loads_strictly_and_matches_its_reference_forward(tmp_path):
    path, sd = sparsh_file(tmp_path)
    enc = load_touch_encoder(path, "auto", img_size=IMG)
    assert enc.layout == "sparsh" and enc.weights_report["sha256"]
    x = torch.rand(2, 6, IMG, IMG, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        got = enc(x)
        t = _patches(x, sd)
        g = IMG // PATCH  # the reference table: (y, x) row-major, sin/cos of y then of x
        ys, xs = torch.meshgrid(torch.arange(g), torch.arange(g), indexing="ij")
        bands = sd["pos_embed.frequency_bands"]
        fy, fx = ys.reshape(-1, 1) * bands[0], xs.reshape(-1, 1) * bands[1]
        t = t + torch.cat([fy.sin(), fy.cos(), fx.sin(), fx.cos()], 1)[:, :D]
        t = torch.cat([sd["register_tokens"].expand(2, -1, -1), t], 1)
        t = _ref_blocks(t, sd, ls=True)
        ref = F.layer_norm(t, (D,), sd["norm.weight"], sd["norm.bias"], eps=1e-6)[:, 1:]
    assert got.shape == (2, g * g, D)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)


def test_t3_loads_strictly_and_returns_all_tokens_unnormalised(tmp_path):
    sd = {}
    r = _blocks(sd)
    sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"] = r(D, 3, PATCH, PATCH), r(D)
    g = IMG // PATCH
    sd["cls_token"], sd["pos_embed"] = r(1, 1, D), r(1, 1 + g * g, D)
    path = tmp_path / "gs_tag.pth"
    torch.save(sd, path)
    enc = load_touch_encoder(path)
    assert enc.layout == "t3"
    x = torch.randn(2, 3, IMG, IMG)
    with torch.no_grad():
        t = torch.cat([sd["cls_token"].expand(2, -1, -1), _patches(x, sd)], 1) + sd["pos_embed"]
        ref = _ref_blocks(t, sd)
        torch.testing.assert_close(enc(x), ref, atol=1e-4, rtol=1e-4)


def tvl_file(tmp_path):
    sd = {}
    r = _blocks(sd, prefix="tactile_encoder.")
    p = "tactile_encoder."
    sd[p + "patch_embed.proj.weight"], sd[p + "patch_embed.proj.bias"] = r(D, 3, PATCH, PATCH), r(D)
    g = IMG // PATCH
    sd[p + "cls_token"], sd[p + "pos_embed"] = r(1, 1, D), r(1, 1 + g * g, D)
    sd[p + "fc_norm.weight"], sd[p + "fc_norm.bias"] = 1 + r(D), r(D)
    sd[p + "head.weight"], sd[p + "head.bias"] = r(96, D), r(96)
    sd["logit_scale"] = torch.tensor(2.6)
    ckpt = {"model": sd, "optimizer": {"state": {}}, "epoch": 3, "scaler": {"scale": 1.0},
            "args": argparse.Namespace(lr=1e-4, model="vit_tiny")}  # fmt: skip
    path = tmp_path / "tvl_enc.pth"
    torch.save(ckpt, path)
    return path, sd


def test_tvl_training_checkpoint_loads_without_unpickling_more_than_its_namespace(tmp_path):
    path, sd = tvl_file(tmp_path)
    import pickle

    with pytest.raises(pickle.UnpicklingError):  # weights_only refuses the Namespace by default
        torch.load(path, weights_only=True)
    enc = load_touch_encoder(path)
    assert enc.layout == "tvl"
    p = "tactile_encoder."
    x = torch.randn(2, 3, IMG, IMG)
    with torch.no_grad():
        t = (
            torch.cat([sd[p + "cls_token"].expand(2, -1, -1), _patches(x, sd, p)], 1)
            + sd[p + "pos_embed"]
        )
        t = _ref_blocks(t, sd, p)[:, 1:].mean(1)
        t = F.layer_norm(t, (D,), sd[p + "fc_norm.weight"], sd[p + "fc_norm.bias"], eps=1e-6)
        ref = F.linear(t, sd[p + "head.weight"], sd[p + "head.bias"])
        torch.testing.assert_close(enc(x), ref, atol=1e-4, rtol=1e-4)


def test_a_wrong_layout_is_an_error_listing_the_keys(tmp_path):
    path, _ = sparsh_file(tmp_path)
    with pytest.raises(
        UserError, match=r"the t3 layout does not fit this file: missing \['cls_token'"
    ):
        load_touch_encoder(path, "t3")
    bad = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(3, 3)}, bad)
    with pytest.raises(UserError, match=r"cannot tell the touch encoder's layout.*conv.weight"):
        load_touch_encoder(bad)


@pytest.mark.parametrize("kind", ["sparsh", "t3", "tvl"])
def test_each_layout_trains_as_the_touch_encoder_and_its_export_rebuilds(tmp_path, kind, capsys):
    import json

    from convitac.cli import main

    if kind == "sparsh":
        path, _ = sparsh_file(tmp_path)
    elif kind == "tvl":
        path, _ = tvl_file(tmp_path)
    else:
        sd = {}
        r = _blocks(sd)
        sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"] = r(D, 3, PATCH, PATCH), r(D)
        sd["cls_token"], sd["pos_embed"] = r(1, 1, D), r(1, 17, D)
        path = tmp_path / "t3.pth"
        torch.save(sd, path)
    args = ["train", "--config", "demo", "--model.name", "test_convitac", "--model.conditioning", "none",
            "--synthetic.num_samples", "96", "--synthetic.num_objects", "24", "--data.image_size", "64",
            "--data.vision_frames", "2", "--data.touch_frames", "2", "--train.epochs", "1",
            "--model.touch_weights", str(path), "--model.freeze_touch", "true",
            "--run.out_dir", str(tmp_path), "--run.name", kind, "--run.progress", "false",
            "--precision", "32-true"]  # fmt: skip
    assert main(args) == 0
    run = tmp_path / kind
    weights = json.loads((run / "weights.json").read_text())
    assert weights["touch_encoder"]["layout"] == kind
    assert len(weights["touch_encoder"]["sha256"]) == 64
    assert main(["eval", str(run)]) == 0  # the export rebuilds the foundation encoder, no file
    assert (
        json.loads((run / "export" / "config.json").read_text())["kwargs"]["touch_layout"]["layout"]
        == kind
    )
