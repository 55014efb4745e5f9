import pytest
import torch

from convitac.models.fusion import (
    FUSIONS,
    AddFusion,
    ConcatFusion,
    SoftmaxWeightedSum,
    create_fusion,
)


def test_add_equals_the_sum():
    v, t = torch.randn(2, 4, 8), torch.randn(2, 4, 8)
    assert torch.equal(AddFusion(8)(v, t), v + t)


def test_concat_doubles_tokens_and_keeps_each_modality():
    v, t = torch.randn(2, 4, 8), torch.randn(2, 4, 8)
    f = ConcatFusion(8)
    out = f(v, t)
    assert out.shape == (2, 8, 8)
    assert torch.allclose(out[:, :4] - f.modality[0], v) and torch.allclose(
        out[:, 4:] - f.modality[1], t
    )


def test_sws_weights_sum_to_one_and_mix():
    f = SoftmaxWeightedSum(8)
    with torch.no_grad():
        f.logits.copy_(torch.tensor([1.0, -0.5]))
    w = f.weights()
    assert w.sum().item() == pytest.approx(1.0) and (w > 0).all()
    v, t = torch.randn(2, 4, 8), torch.randn(2, 4, 8)
    assert torch.allclose(f(v, t), w[0] * v + w[1] * t)
    f(v, t).sum().backward()
    assert f.logits.grad is not None and f.logits.grad.abs().sum() > 0


def test_registry_of_fusions():
    assert set(FUSIONS) == {"add", "concat", "sws"}
    with pytest.raises(ValueError, match="fusion must be one of"):
        create_fusion("mean", 8)
