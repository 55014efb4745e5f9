"""The baselines' objectives against references written term by term from their equations."""

import math

import pytest
import torch
import torch.nn.functional as F

from convitac.losses.contrastive import (
    DINOLoss,
    MemoryBankNCE,
    info_nce,
    mvitac_loss,
    symmetric_info_nce,
)


def _info_nce_ref(q, k, t):
    q, k = F.normalize(q, dim=1), F.normalize(k, dim=1)
    total = 0.0
    for i in range(len(q)):
        num = math.exp(float(q[i] @ k[i]) / t)
        den = sum(math.exp(float(q[i] @ k[j]) / t) for j in range(len(k)))
        total += -math.log(num / den)
    return total / len(q)


def test_info_nce_and_symmetric_match_the_sum_over_pairs():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(6, 5, generator=g), torch.randn(6, 5, generator=g)
    assert float(info_nce(q, k, 0.07)) == pytest.approx(_info_nce_ref(q, k, 0.07), rel=1e-4)
    sym = 0.5 * (_info_nce_ref(q, k, 0.2) + _info_nce_ref(k, q, 0.2))
    assert float(symmetric_info_nce(q, k, 0.2)) == pytest.approx(sym, rel=1e-4)
    # Aligned pairs far apart from the rest give a loss near zero.
    e = torch.eye(6)
    assert float(info_nce(e, e, 0.05)) < 1e-6


def test_mvitac_loss_is_the_four_terms_with_the_right_pairing():
    g = torch.Generator().manual_seed(1)
    names = ("intra_v", "intra_t", "inter_v", "inter_t")
    q = {n: torch.randn(5, 4, generator=g) for n in names}
    k = {n: torch.randn(5, 4, generator=g) for n in names}
    total, terms = mvitac_loss(q, k, 0.1)
    ref = {
        "l_vv": _info_nce_ref(q["intra_v"], k["intra_v"], 0.1),
        "l_tt": _info_nce_ref(q["intra_t"], k["intra_t"], 0.1),
        "l_vt": _info_nce_ref(q["inter_v"], k["inter_t"], 0.1),  # vision query, tactile key
        "l_tv": _info_nce_ref(q["inter_t"], k["inter_v"], 0.1),
    }
    for n, v in ref.items():
        assert terms[n] == pytest.approx(v, rel=1e-4)
    assert float(total) == pytest.approx(sum(ref.values()), rel=1e-4)


def _nce_ref(logits, z, k_neg, n_data):
    # CMC Eq. 10-12: h(x) = P(x) / (P(x) + K Pn), P = exp(s / tau) / Z, Pn = 1 / N.
    x = [[math.exp(v) / z for v in row] for row in logits.tolist()]
    pn, total = 1.0 / n_data, 0.0
    for row in x:
        total -= math.log(row[0] / (row[0] + k_neg * pn + 1e-7))
        total -= sum(math.log(k_neg * pn / (v + k_neg * pn + 1e-7)) for v in row[1:])
    return total / len(x)


def test_cmc_nce_criterion_matches_eq_12_and_estimates_z_once():
    torch.manual_seed(0)
    n, d, k = 20, 8, 5
    crit = MemoryBankNCE(n, d, negatives=k, temperature=0.1, momentum=0.5, criterion="nce")
    zv, zt = F.normalize(torch.randn(4, d), dim=1), F.normalize(torch.randn(4, d), dim=1)
    index = torch.tensor([0, 3, 7, 11])
    bank_v, bank_t = crit.bank_v.clone(), crit.bank_t.clone()
    torch.manual_seed(5)
    loss, parts = crit(zv, zt, index)
    torch.manual_seed(5)
    noise = torch.randint(n, (4, k))
    rows = torch.cat([index[:, None], noise], 1)
    logits_v = torch.einsum("bkd,bd->bk", bank_t[rows], zv) / 0.1  # vision anchors, touch bank
    logits_t = torch.einsum("bkd,bd->bk", bank_v[rows], zt) / 0.1
    z_t = float(torch.exp(logits_v).mean()) * n  # Z from the first batch
    z_v = float(torch.exp(logits_t).mean()) * n
    ref_v, ref_t = _nce_ref(logits_v, z_t, k, n), _nce_ref(logits_t, z_v, k, n)
    assert parts["l_v"] == pytest.approx(ref_v, rel=1e-4)
    assert parts["l_t"] == pytest.approx(ref_t, rel=1e-4)
    assert float(loss) == pytest.approx(ref_v + ref_t, rel=1e-4)
    # Bank update: normalise(m * old + (1 - m) * z) at the batch's rows, others untouched.
    want = F.normalize(bank_v[index] * 0.5 + zv * 0.5, dim=1)
    assert torch.allclose(crit.bank_v[index], want, atol=1e-6)
    others = torch.ones(n, dtype=torch.bool)
    others[index] = False
    assert torch.equal(crit.bank_v[others], bank_v[others])
    # Z is kept after the first batch.
    z_first = float(crit.z_t)
    crit(zv, zt, index)
    assert float(crit.z_t) == z_first


def test_cmc_softmax_criterion_is_cross_entropy_over_k_plus_one():
    torch.manual_seed(0)
    crit = MemoryBankNCE(10, 4, negatives=3, temperature=0.5, criterion="softmax")
    zv, zt = torch.randn(2, 4), torch.randn(2, 4)
    index = torch.tensor([1, 2])
    bank_t = crit.bank_t.clone()
    torch.manual_seed(3)
    _, parts = crit(zv, zt, index)
    torch.manual_seed(3)
    noise = torch.randint(10, (2, 3))
    rows = torch.cat([index[:, None], noise], 1)
    logits = torch.einsum("bkd,bd->bk", bank_t[rows], F.normalize(zv, dim=1)) / 0.5
    ref = sum(-math.log(math.exp(r[0]) / sum(math.exp(v) for v in r)) for r in logits.tolist()) / 2
    assert parts["l_v"] == pytest.approx(ref, rel=1e-4)
    with pytest.raises(ValueError, match="criterion"):
        MemoryBankNCE(10, 4, criterion="hinge")


def test_dino_loss_cross_entropy_over_different_views_and_centre_update():
    g = torch.Generator().manual_seed(0)
    s = [torch.randn(3, 6, generator=g) for _ in range(2)]
    t = [torch.randn(3, 6, generator=g) for _ in range(2)]
    loss_fn = DINOLoss(6, student_temp=0.1, teacher_temp=0.04, center_momentum=0.9)
    loss_fn.center.fill_(0.25)
    centre = loss_fn.center.clone()
    loss = float(loss_fn(s, t))
    ref, n = 0.0, 0
    for i in range(2):
        for j in range(2):
            if i == j:
                continue
            p = F.softmax((t[i] - centre) / 0.04, -1)
            ref += float((-(p * F.log_softmax(s[j] / 0.1, -1)).sum(-1)).mean())
            n += 1
    assert loss == pytest.approx(ref / n, rel=1e-5)
    want = centre * 0.9 + torch.cat(t).mean(0, keepdim=True) * 0.1
    assert torch.allclose(loss_fn.center, want, atol=1e-6)


def test_dino_loss_agrees_with_lightly():
    lightly = pytest.importorskip("lightly.loss")
    g = torch.Generator().manual_seed(2)
    s = [torch.randn(4, 8, generator=g) for _ in range(2)]
    t = [torch.randn(4, 8, generator=g) for _ in range(2)]
    ours = DINOLoss(8, 0.1, 0.04, 0.9)
    theirs = lightly.DINOLoss(
        output_dim=8,
        warmup_teacher_temp=0.04,
        teacher_temp=0.04,
        student_temp=0.1,
        center_momentum=0.9,
    )
    assert float(ours(s, t)) == pytest.approx(float(theirs(t, s, epoch=0)), rel=1e-5)
