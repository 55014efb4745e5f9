"""Stage 1's val score: cross-modal alignment on held-out pairs, and the "not trained" mark."""

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from convitac.engine.pretrain import (
    STAGE1_ALPHA,
    STAGE1_PERMUTATIONS,
    paired_frames,
    permutation_p,
    pretrain,
    stage1_not_trained,
    stage1_val_score,
)
from convitac.losses.ntxent import NTXentLoss

from .test_engine import _cfg


class _Fabric:
    def to_device(self, x):
        return x


class _Pre:
    background = "none"

    def unit(self, x, modality):
        return x.float() / 255.0

    def norm(self, x, modality):
        return x


class _ColourEncoder(nn.Module):
    """Tokens = each frame's mean colour (one token); the projector a fixed linear map."""

    def __init__(self):
        super().__init__()
        self.projector = nn.Linear(3, 3, bias=False)
        with torch.no_grad():
            self.projector.weight.copy_(torch.tensor([[1.0, 0, 0], [0, 2.0, 0], [0.5, 0, 1.0]]))

    def forward_tokens(self, x, modality="vision"):
        return x.mean((2, 3))[:, None, :]


class _Pairs:
    """``n`` samples whose touch frames are the vision frames of ``order`` (flat colours), with
    ``labels`` for the task ``material`` when given."""

    def __init__(self, n, order, labels=None):
        g = torch.Generator().manual_seed(0)
        colours = torch.randint(0, 256, (n, 3), generator=g, dtype=torch.uint8)
        frames = colours[:, None, :, None, None].expand(n, 2, 3, 4, 4).contiguous()
        self.vision, self.touch = frames, frames[order].contiguous()
        self.labels = labels

    def __len__(self):
        return len(self.vision)

    def get_batch(self, idx):
        idx = torch.as_tensor(idx)
        batch = {"vision": self.vision[idx], "touch": self.touch[idx]}
        if self.labels is not None:
            batch["labels"] = {"material": self.labels[idx]}
        return batch


def _score(data):
    return stage1_val_score(_ColourEncoder(), data, _Pre(), _Fabric(), 0.2, 8)


def test_val_score_is_nt_xent_and_retrieval_of_the_middle_frames_against_a_reference():
    n = 20
    aligned, shuffled = _Pairs(n, torch.arange(n)), _Pairs(n, torch.roll(torch.arange(n), 1))
    good, bad = _score(aligned), _score(shuffled)
    assert good["val_top1"] == 1.0 and bad["val_top1"] == 0.0
    assert good["val_top1_chance"] == pytest.approx(1 / n)
    assert good["val_nt_xent_chance"] == pytest.approx(math.log(2 * n - 1))
    # the reference: Eq. 4's cross-modal NT-Xent of the projected mean colours, written out here
    enc = _ColourEncoder()
    for data, got in ((aligned, good), (shuffled, bad)):
        v = data.vision[:, 1].float().mean((2, 3)) / 255.0
        t = data.touch[:, 1].float().mean((2, 3)) / 255.0
        z = nn.functional.normalize(torch.cat([enc.projector(v), enc.projector(t)]), dim=1)
        sim = z @ z.T / 0.2
        sim.fill_diagonal_(-math.inf)
        pos = torch.cat([torch.arange(n, 2 * n), torch.arange(n)])
        ref = float((torch.logsumexp(sim, 1) - sim[torch.arange(2 * n), pos]).mean().detach())
        assert got["val_nt_xent"] == pytest.approx(ref, rel=1e-5)
        assert got["val_nt_xent"] == pytest.approx(
            float(NTXentLoss(0.2)(enc.projector(v), enc.projector(t)).detach()), rel=1e-5
        )
    assert good["val_nt_xent"] < bad["val_nt_xent"]


def test_label_retrieval_counts_a_nearest_frame_of_the_same_class():
    n = 20
    labels = torch.arange(n) // 4  # five classes of four
    within = torch.tensor([4 * (i // 4) + (i + 1) % 4 for i in range(n)])  # the next of its class
    data = _Pairs(n, within, labels)
    score = stage1_val_score(_ColourEncoder(), data, _Pre(), _Fabric(), 0.2, 8, task="material")
    assert score["val_top1"] == 0.0 and score["val_label_top1"] == 1.0
    assert score["val_label_chance"] == pytest.approx(5 * (1 / 5) ** 2)
    across = _Pairs(n, torch.roll(torch.arange(n), 4), labels)  # every touch frame of another class
    assert _score_task(across)["val_label_top1"] == 0.0
    unlabelled = labels.clone()
    unlabelled[:4] = -1  # samples without the task's label are left out of the label count
    part = _Pairs(n, within, unlabelled)
    got = stage1_val_score(_ColourEncoder(), part, _Pre(), _Fabric(), 0.2, 8, task="material")
    assert got["val_label_top1"] == 1.0 and got["val_label_chance"] == pytest.approx(0.25)
    assert "val_label_top1" not in _score(data)  # no task: no label count


def _score_task(data):
    return stage1_val_score(_ColourEncoder(), data, _Pre(), _Fabric(), 0.2, 8, task="material")


def test_the_val_score_leaves_mode_buffers_and_rng_alone():
    enc = _ColourEncoder().train()
    enc.projector = nn.Sequential(nn.Linear(3, 3), nn.BatchNorm1d(3))  # as E^c's projector
    buffers = {k: v.clone() for k, v in enc.state_dict().items()}
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    score = stage1_val_score(enc, _Pairs(10, torch.arange(10)), _Pre(), _Fabric(), 0.2, 4)
    assert enc.training and torch.equal(torch.rand(3), expected)
    assert all(torch.equal(v, enc.state_dict()[k]) for k, v in buffers.items())
    assert np.isfinite(score["val_nt_xent"])


def test_the_projector_normalises_each_modality_on_its_own():
    """A touch stream offset by a constant from vision aligns once each modality is batch
    normalised alone (training's per-modality passes), not under running statistics of both."""
    enc = _ColourEncoder()
    enc.projector = nn.Sequential(nn.Linear(3, 3), nn.BatchNorm1d(3, affine=False)).eval()
    with torch.no_grad():
        enc.projector[0].weight.copy_(torch.eye(3))
        enc.projector[0].bias.zero_()
    data = _Pairs(16, torch.arange(16))
    data.touch = (data.touch.int() // 2 + 100).to(torch.uint8)  # same order, other scale + offset
    pooled = {k: getattr(data, k)[:, 1].float().mean((2, 3)) / 255.0 for k in ("vision", "touch")}
    with torch.no_grad():  # eval(): one set of statistics for both modalities
        mixed = float(NTXentLoss(0.2)(*(enc.projector(x) for x in pooled.values())))
    score = stage1_val_score(enc.eval(), data, _Pre(), _Fabric(), 0.2, 8)
    assert score["val_nt_xent"] < 0.5 * score["val_nt_xent_chance"]
    assert score["val_nt_xent"] < mixed - 1.0


def test_stage1_not_trained_is_the_permutation_test():
    assert stage1_not_trained(1.0) and stage1_not_trained(2 * STAGE1_ALPHA)
    assert not stage1_not_trained(STAGE1_ALPHA) and not stage1_not_trained(0.001)
    assert not stage1_not_trained(None) and not stage1_not_trained("")
    assert 1 / (STAGE1_PERMUTATIONS + 1) <= STAGE1_ALPHA / 10  # p resolves to below 0.01


def test_permutation_p_against_a_brute_force_nt_xent_null():
    """The statistic (mean paired cosine) orders pairings as NT-Xent over the whole set does:
    p equals the share of shuffled pairings whose full NT-Xent is at most the true one's."""
    g = torch.Generator().manual_seed(3)
    zv = torch.randn(12, 4, generator=g)
    zt = zv + 1.5 * torch.randn(12, 4, generator=g)  # weakly aligned
    loss = NTXentLoss(0.2)
    observed = float(loss(zv, zt))
    gp = torch.Generator().manual_seed(0)
    perms = torch.argsort(torch.rand(199, 12, generator=gp), 1)
    brute = (1 + sum(float(loss(zv, zt[p])) <= observed + 1e-6 for p in perms)) / 200
    assert permutation_p(zv, zt, 199, seed=0) == pytest.approx(brute)


def test_the_mark_both_ways():
    """Aligned pairs pass; the same encoder on shuffled pairs, and a constant encoder, fail."""
    aligned = _Pairs(60, torch.arange(60))
    shuffled = _Pairs(60, torch.randperm(60, generator=torch.Generator().manual_seed(1)))
    kw = {"permutations": STAGE1_PERMUTATIONS}
    good = stage1_val_score(_ColourEncoder(), aligned, _Pre(), _Fabric(), 0.2, 16, **kw)
    bad = stage1_val_score(_ColourEncoder(), shuffled, _Pre(), _Fabric(), 0.2, 16, **kw)
    assert good["val_perm_p"] == pytest.approx(1 / (STAGE1_PERMUTATIONS + 1))
    assert not stage1_not_trained(good["val_perm_p"])
    assert stage1_not_trained(bad["val_perm_p"])
    constant = _ColourEncoder()
    constant.forward_tokens = lambda x, modality="vision": torch.ones(len(x), 1, 3)
    flat = stage1_val_score(constant, aligned, _Pre(), _Fabric(), 0.2, 16, **kw)
    assert flat["val_perm_p"] == 1.0 and stage1_not_trained(flat["val_perm_p"])


def test_the_val_score_reads_the_ceiling_as_a_captured_share():
    data = _Pairs(40, torch.arange(40), labels=torch.arange(40) % 4)
    perfect = {"nt_xent": 0.5, "top1": 1.0, "label_top1": 1.0}
    score = stage1_val_score(
        _ColourEncoder(), data, _Pre(), _Fabric(), 0.2, 8, task="material", ceiling=perfect
    )
    chance = score["val_nt_xent_chance"]
    assert score["val_captured"] == pytest.approx((chance - score["val_nt_xent"]) / (chance - 0.5))
    assert score["val_top1_captured"] == pytest.approx((score["val_top1"] - 1 / 40) / (1 - 1 / 40))
    assert score["val_label_top1_ceiling"] == 1.0


def test_a_world_that_shares_nothing_has_no_captured_share():
    """At `synthetic.shared none` every ceiling is chance. The label share used to be computed
    anyway, from a float32 chance against the float64 ceiling: 1.7e6 and -2.5e6 for encoders
    at chance (world v3, 2026-12-25). Now no share is given and the verdict says why; the raw
    scores and the permutation p stay."""
    from convitac.data.worlds.limits import captured, shares_nothing
    from convitac.engine.pretrain import stage1_verdict

    labels = torch.tensor([0] * 13 + [1] * 9 + [2] * 11 + [3] * 7)  # shares 13, 9, 11, 7 of 40
    data = _Pairs(40, torch.arange(40), labels=labels)
    chance = math.log(2 * 40 - 1)
    nothing = {
        "nt_xent": chance,
        "top1": 1 / 40,
        "label_top1": (13**2 + 9**2 + 11**2 + 7**2) / 1600,
    }
    score = stage1_val_score(
        _ColourEncoder(), data, _Pre(), _Fabric(), 0.2, 8, task="material", ceiling=nothing,
        permutations=99,
    )  # fmt: skip
    for share in ("val_captured", "val_top1_captured", "val_label_captured"):
        assert share not in score, share
    assert score["val_nt_xent_ceiling"] == chance and "val_perm_p" in score
    assert score["val_label_chance"] == pytest.approx(nothing["label_top1"], abs=1e-12)
    lines = stage1_verdict(score, "material")
    assert "share no material information: no ceiling" in lines[-1]
    assert ("on what both frames show of the press" in lines[-1]) == (
        not stage1_not_trained(score["val_perm_p"])
    )
    untrained = stage1_verdict(dict(score, val_perm_p=0.5), "material")
    assert (
        untrained[-1] == "this world's camera and touch share no material information: no ceiling"
    )
    assert shares_nothing(chance, float(np.float32(chance)))  # float32 rounding is nothing
    assert captured(chance - 0.1, chance, chance - 0.2) == pytest.approx(0.5)


def test_a_share_above_the_ceiling_is_explained_not_left_to_look_like_a_bug():
    """On a world whose shared material content is small (`block`: one bit), a trained encoder
    beats the ceiling's NT-Xent through what both frames show of the one press; the verdict
    says so and points at the same-material share."""
    from convitac.engine.pretrain import stage1_verdict

    over = {"val_perm_p": 0.001, "val_captured": 1.83, "val_top1_captured": 5.5,
            "val_label_captured": 0.72}  # fmt: skip  # seed 0 at `block`, 4x the objects
    lines = stage1_verdict(over, "material")
    assert "NT-Xent 183%, instance top-1 550%, same-material top-1 72%" in lines[1]
    assert lines[2].startswith("above 100%") and "same-material top-1" in lines[2]
    under = dict(over, val_captured=0.84, val_top1_captured=0.9)
    assert not any("above 100%" in x for x in stage1_verdict(under, "material"))
    no_label = {k: v for k, v in over.items() if k != "val_label_captured"}
    assert "same-material" not in stage1_verdict(no_label, None)[2]


def test_the_val_frames_follow_stage_1s_frame_rule():
    """``random``: frames drawn once from a fixed seed (the same pairs every call), vision and
    touch at the same time; ``middle``: the middle frame."""
    v = torch.arange(6 * 4).view(6, 4, 1, 1, 1).expand(6, 4, 3, 2, 2)
    t = v[:, :2]  # half the frames: frame j of touch is at vision frame 2j
    mid_v, mid_t = paired_frames(v, t, middle=True)
    assert (mid_v[:, 0, 0, 0] % 4 == 2).all() and (mid_t[:, 0, 0, 0] % 4 == 1).all()
    a = paired_frames(v, t, generator=torch.Generator().manual_seed(0))
    b = paired_frames(v, t, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert torch.equal((a[0][:, 0, 0, 0] % 4) // 2, a[1][:, 0, 0, 0] % 4)


def test_pretrain_logs_the_val_score_every_epoch_without_changing_training(tmp_path, tiny_data):
    splits = {
        "train": tiny_data.subset(np.arange(160)),
        "val": tiny_data.subset(np.arange(160, 200)),
    }
    over = {"contrastive.epochs": 2, "run.name": "a"}
    with_val = pretrain(_cfg(tmp_path, **over), splits)
    rows = [json.loads(x) for x in (with_val["run_dir"] / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in rows if "epochs_run" in r]
    assert len(epochs) == 2 and all(0.0 <= r["val_top1"] <= 1.0 for r in epochs)
    assert all(0.0 <= r["val_label_top1"] <= 1.0 and r["val_label_chance"] > 0 for r in epochs)
    assert all(r["val_nt_xent_chance"] == pytest.approx(math.log(79)) for r in epochs)
    assert with_val["val_nt_xent"] == epochs[-1]["val_nt_xent"]
    assert all(0 < r["val_perm_p"] <= 1 for r in epochs)
    assert with_val["not_trained"] == stage1_not_trained(with_val["val_perm_p"])
    without = pretrain(_cfg(tmp_path, **{**over, "run.name": "b"}), {"train": splits["train"]})
    assert without["val_nt_xent"] is None and not without["not_trained"]
    assert without["loss"] == with_val["loss"]  # the score reads val, it does not train on it
