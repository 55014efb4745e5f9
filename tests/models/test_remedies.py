"""The modality-use remedies, each tested for the invariant it promises (not only that it runs)."""

import math

import numpy as np
import pytest
import torch

from convitac.engine.modality import modality_drop_codes, modulate, ogm_coefficients
from convitac.models import create_model

ARGS = dict(num_classes=3, img_size=32, vision_frames=2, touch_frames=2)


def _model(**kw):
    torch.manual_seed(0)
    return create_model("test_convitac", **{**ARGS, "conditioning_source": "learned", **kw}).eval()


def test_per_modality_attention_gives_touch_its_own_softmax_and_a_route_to_the_head():
    model = _model(cec_attend="per_modality")
    cec = model.cec
    dim = cec.norm_q.normalized_shape[0]
    b, p = 2, 16
    tokens = cec.encode(torch.zeros(b, 2, 3, 32, 32), torch.zeros(b, 2, 3, 32, 32))
    nv = cec.num_vision_tokens(tokens.shape[1], 2, 2)
    vision = torch.ones(b, p, dim)  # every vision token the same
    # touch keys made unattractive: with one softmax they would get almost no mass
    t1, t2 = torch.randn(b, p, dim) * 1e-3, torch.randn(b, p, dim) * 1e-3 + 0.5
    with torch.no_grad():
        out1, w1 = cec(torch.cat([vision, t1], 1), tokens, nv, return_attention=True)
        out2, _ = cec(torch.cat([vision, t2], 1), tokens, nv, return_attention=True)
    assert out1.shape == (b, 2 * dim)
    # the touch half of the weights is a softmax of its own: it sums to 1 for every query
    assert torch.allclose(w1[..., p:].sum(-1), torch.ones_like(w1[..., p:].sum(-1)), atol=1e-5)
    assert torch.allclose(w1[..., :p].sum(-1), torch.ones_like(w1[..., :p].sum(-1)), atol=1e-5)
    # touch reaches the head: only the touch half of the output moves with the touch tokens
    assert torch.allclose(out1[:, :dim], out2[:, :dim], atol=1e-6)
    assert not torch.allclose(out1[:, dim:], out2[:, dim:], atol=1e-4)
    with pytest.raises(ValueError, match="needs --model.fusion concat"):
        _model(cec_attend="per_modality", fusion="add")


class VisionOnly(torch.nn.Module):
    """An attention that reads only the first half of the keys (vision): attention forced there."""

    def forward(self, q, kv, return_attention=False):
        half = kv.shape[1] // 2
        out = kv[:, :half].mean(1, keepdim=True).expand(-1, q.shape[1], -1)
        w = torch.zeros(q.shape[0], 1, q.shape[1], kv.shape[1])
        w[..., :half] = 1 / half
        return (out, w) if return_attention else out


def test_pool_residual_keeps_touch_when_attention_ignores_it():
    v = torch.rand(2, 2, 3, 32, 32)
    t1, t2 = torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32)
    outs = {}
    for residual in (False, True):
        model = _model(cec_pool_residual=residual)
        model.cec.attn = VisionOnly()
        with torch.no_grad():
            outs[residual] = (model(v, t1), model(v, t2))
    # CEC alone, attention on vision: the touch input cannot reach the logits
    assert torch.allclose(*outs[False], atol=1e-6)
    # with the fusion's pooled per-modality path beside CEC it does
    assert not torch.allclose(*outs[True], atol=1e-4)


def test_modality_dropout_masks_exactly_the_share_asked_each_epoch():
    for n, share in ((960, 0.25), (100, 0.3), (7, 0.5)):
        for epoch in (0, 1):
            codes = modality_drop_codes(n, share, seed=3, epoch=epoch)
            assert int((codes > 0).sum()) == round(share * n)
            assert abs(int((codes == 1).sum()) - int((codes == 2).sum())) <= 1
    assert not np.array_equal(
        modality_drop_codes(100, 0.3, 3, 0), modality_drop_codes(100, 0.3, 3, 1)
    )
    assert (modality_drop_codes(50, 0.0, 0, 0) == 0).all()


def test_a_masked_modality_no_longer_reaches_the_output():
    model = _model(conditioning="none", mask_tokens=True)
    v1, v2, t = (
        torch.rand(2, 2, 3, 32, 32),
        torch.rand(2, 2, 3, 32, 32),
        torch.rand(2, 2, 3, 32, 32),
    )
    drop = torch.tensor([1, 0])  # sample 0: vision masked
    with torch.no_grad():
        a, _ = model.forward_train(v1, t, None, drop)
        b, _ = model.forward_train(v2, t, None, drop)
    assert torch.allclose(a[0], b[0], atol=1e-6) and not torch.allclose(a[1], b[1], atol=1e-4)


def test_aux_heads_do_not_change_the_logits_and_leave_with_the_export(tmp_path):
    torch.manual_seed(0)
    plain = create_model("test_convitac", **ARGS, conditioning="none").eval()
    torch.manual_seed(0)
    with_aux = create_model("test_convitac", **ARGS, conditioning="none", aux_heads=True).eval()
    v, t = torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32)
    with torch.no_grad():
        logits, aux = with_aux.forward_train(v, t)
        assert torch.equal(logits, with_aux(v, t)) and torch.equal(logits, plain(v, t))
    assert set(aux) == {"vision", "touch"} and aux["touch"].shape == (2, 3)
    from convitac.engine.train import inference_state, spec_kwargs

    assert not [k for k in inference_state(with_aux) if k.startswith("aux_heads")]
    assert "aux_heads" not in spec_kwargs({"aux_heads": True, "mask_tokens": True, "depth": 1})


def test_training_with_aux_heads_exports_none_and_eval_reads_best_ckpt(tmp_path):
    from safetensors.torch import load_file

    from convitac.cli import main
    from convitac.config import build_config
    from convitac.engine.train import train
    from convitac.experiments.demo import QUICK

    cfg = build_config(
        None,
        {**QUICK, "synthetic.num_samples": 192, "run.progress": False, "train.epochs": 1,
         "model.conditioning": "none", "train.aux_heads": 0.5, "train.modality_dropout": 0.25,
         "train.ogm_alpha": 0.3, "run.out_dir": str(tmp_path), "run.name": "r"},
    )  # fmt: skip
    res = train(cfg)
    keys = load_file(str(res["run_dir"] / "export" / "model.safetensors")).keys()
    assert not [k for k in keys if k.startswith(("aux_heads", "mask_tokens"))]
    assert main(["eval", str(res["run_dir"] / "best.ckpt")]) == 0


def test_ogm_ge_is_eq_10_and_the_released_code():
    """Peng et al.'s Eq. 10 and GeWu-Lab/OGM-GE_CVPR2022 main.py: the dominant modality's
    coefficient is 1 - tanh(alpha * rho) (not alpha * (rho - 1)), the other's 1; the noise goes on
    both encoders, its spread the gradient's std before scaling; only weight matrices and kernels
    are modulated (biases, norms, the position table untouched)."""
    model = _model(conditioning="none")
    pair = (model.vision_encoder, model.touch_encoder)
    for p in model.parameters():
        p.grad = torch.randn_like(p)
    before = {n: p.grad.clone() for n, p in model.named_parameters()}
    y = torch.tensor([0, 1, 2, 0])
    aux = {  # vision confident and right, touch unsure: vision dominates
        "vision": torch.tensor([[4.0, 0, 0], [0, 4.0, 0], [0, 0, 4.0], [4.0, 0, 0]]),
        "touch": torch.zeros(4, 3),
    }
    coeffs = ogm_coefficients(aux, y, alpha=0.5)
    s_v = 4 * math.exp(4) / (math.exp(4) + 2)
    s_t = 4 / 3
    assert coeffs["vision"] == pytest.approx(1 - math.tanh(0.5 * s_v / s_t))
    assert coeffs["touch"] == 1.0
    # the worked case: alpha 0.5, rho 1.2 gives 0.46 (the old form gave 0.90)
    rho = 1.2
    assert 1 - math.tanh(0.5 * rho) == pytest.approx(0.463, abs=1e-3)
    modulate(pair, coeffs, noise=False)
    weights = {id(p) for enc in pair for p in enc.parameters() if p.ndim in (2, 4)}
    for n, p in model.named_parameters():
        if n.startswith("vision_encoder.") and id(p) in weights:
            assert torch.allclose(p.grad, before[n] * coeffs["vision"])
        else:  # touch (coefficient 1), vision's biases / norms / position table, fusion, head
            assert torch.equal(p.grad, before[n])
    # OGM-GE's noise: on both encoders' weights, spread from the unscaled gradient
    for n, p in model.named_parameters():
        p.grad = before[n].clone()
    torch.manual_seed(0)
    modulate(pair, {"vision": 0.5, "touch": 1.0}, noise=True)
    for n, p in model.named_parameters():
        moved = not torch.equal(p.grad, before[n])
        in_encoder = n.startswith(("vision_encoder.", "touch_encoder."))
        assert moved == (in_encoder and id(p) in weights), n
    big = max(
        (p for p in model.vision_encoder.parameters() if p.ndim == 2), key=lambda p: p.numel()
    )
    name = next(n for n, q in model.named_parameters() if q is big)
    residual = big.grad - 0.5 * before[name]
    assert float(residual.std()) == pytest.approx(float(before[name].std()), rel=0.15)
    # the other way round: touch dominant
    flipped = ogm_coefficients({"vision": aux["touch"], "touch": aux["vision"]}, y, alpha=0.5)
    assert flipped["vision"] == 1.0 and flipped["touch"] == pytest.approx(coeffs["vision"])
