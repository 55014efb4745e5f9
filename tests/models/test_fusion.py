import pytest
import torch
from torch import nn

from convitac.models import create_model
from convitac.models.fusion import (
    FUSIONS,
    AddFusion,
    ConcatFusion,
    SoftmaxWeightedSum,
    create_fusion,
)
from convitac.models.heads import ClassifierHead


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
    pooled = f.pool(out)  # the modalities stay apart up to the head
    assert pooled.shape == (2, 16) and f.pooled_dim == 16
    assert torch.allclose(pooled[:, :8], v.mean(1) + f.modality[0])


def test_sws_weights_are_per_channel_input_dependent_softmaxes():
    torch.manual_seed(0)
    f = SoftmaxWeightedSum(8)
    v, t = torch.randn(2, 4, 8), torch.randn(2, 4, 8)
    w = f.weights(v, t)  # (B, 2, D)
    assert w.shape == (2, 2, 8) and torch.allclose(w.sum(1), torch.ones(2, 8))
    assert (w > 0).all() and not torch.allclose(w[0], w[1])  # differs per sample
    assert w[0].std(1).max() > 1e-3  # and per channel: not two global scalars
    expected = w[:, :1] * v + w[:, 1:] * t
    assert torch.allclose(f(v, t), expected)
    f(v, t).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in f.parameters())


def test_registry_of_fusions():
    assert set(FUSIONS) == {"add", "concat", "sws"}
    with pytest.raises(ValueError, match="fusion must be one of"):
        create_fusion("mean", 8)


# ---- add / concat / sws are different function classes, with and without CEC --------------


@pytest.mark.parametrize("conditioning", ["none", "both"])
def test_only_add_depends_on_the_modalities_through_their_sum(conditioning):
    """Moving features from one modality to the other changes concat and sws, never add.

    Every add network, whatever its weights, is invariant to (f^v + d, f^t - d); so no setting of
    add can match a concat or sws network whose output changes under that move.
    """
    torch.manual_seed(0)
    v, t = torch.randn(3, 16, 32), torch.randn(3, 16, 32)
    d = torch.randn(3, 16, 32)
    tokens = torch.randn(3, 4 * 16, 32)  # E^c tokens for 2 + 2 frames
    changed = {}
    for name in FUSIONS:
        torch.manual_seed(1)
        m = create_model("test_convitac", num_classes=4, fusion=name, conditioning=conditioning)
        m.eval()

        def tail(a, b, m=m):
            fused = m.fusion(a, b)
            if m.cec is None:
                return m.forward_head(m.fusion.pool(fused))
            ids = m.cec.modality_ids(32, 32)
            return m.forward_head(m.cec(fused, tokens, ids))

        with torch.no_grad():
            changed[name] = (tail(v, t) - tail(v + d, t - d)).abs().max().item()
    assert changed["add"] < 1e-5
    assert changed["concat"] > 1e-3 and changed["sws"] > 1e-3


class _Tail(nn.Module):
    def __init__(self, fusion: str, dim: int = 8, classes: int = 3) -> None:
        super().__init__()
        self.fusion = create_fusion(fusion, dim)
        self.head = ClassifierHead(self.fusion.pooled_dim, classes)

    def forward(self, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.head(self.fusion.pool(self.fusion(v, t)))


def _fit(model: nn.Module, v, t, target, steps: int = 600) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(steps):
        loss = (model(v, t) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach()) / float(target.var())


@pytest.mark.slow  # make test-all: keeps make test within about 3 minutes
def test_concat_and_sws_cannot_fit_each_other_as_they_fit_themselves():
    """Fit each family to another's outputs on fixed inputs; a reparametrisation would reach ~0.

    The reference point is fitting a fresh network of the same family (other initialisation).
    """
    torch.manual_seed(0)
    v, t = torch.randn(256, 4, 8), torch.randn(256, 4, 8)
    targets = {}
    for name in ("concat", "sws"):
        torch.manual_seed(10)
        teacher = _Tail(name)
        with torch.no_grad():  # make the teacher's fusion clearly non-trivial
            for p in teacher.parameters():
                p.mul_(3.0)
            targets[name] = teacher(v, t)
    rel = {}
    for student in ("add", "concat", "sws"):
        for teacher in ("concat", "sws"):
            torch.manual_seed(20)
            rel[student, teacher] = _fit(_Tail(student), v, t, targets[teacher])
    for teacher in ("concat", "sws"):
        own = rel[teacher, teacher]
        for student in {"add", "concat", "sws"} - {teacher}:
            assert rel[student, teacher] > 3 * own + 1e-3, (student, teacher, rel)
