"""The shared-information axis (``synthetic.shared``): what each level lets the two modalities
share, checked against Monte-Carlo estimates from the worlds' own samples, the Stage-1 ceiling
against an oracle encoder built from the generative factors, and ``block`` against today's
worlds byte for byte."""

import hashlib
import math

import numpy as np
import pytest
import torch

from convitac.config import build_config, validate
from convitac.data import world_from_config
from convitac.data.worlds.limits import (
    captured,
    cross_fitted,
    mutual_information_bits,
    stage1_ceiling,
)
from convitac.data.worlds.materials import SHARED_LEVELS, object_factors, shared_bits
from convitac.data.worlds.probes import ProbeWorld
from convitac.data.worlds.procedural import SyntheticWorld
from convitac.engine.pretrain import _retrieval_top1
from convitac.errors import UserError
from convitac.losses.ntxent import NTXentLoss

# (bits shared, best material accuracy from vision alone, from touch alone) with one object in view
EXPECTED = {"none": (0.0, 0.25, 0.25), "block": (1.0, 0.5, 0.5), "most": (2.0, 0.5, 0.5),
            "all": (3.0, 1.0, 1.0)}  # fmt: skip


def _digest(ds) -> str:
    h = hashlib.sha256()
    for a in (ds.vision, ds.touch, *[ds.labels[k] for k in sorted(ds.labels)]):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def test_block_is_todays_worlds_sample_for_sample():
    """Digests written by the code before the axis existed (main 6a06369)."""
    assert _digest(ProbeWorld(num_objects=48, image_size=32, seed=3).generate(300)) == (
        "c4a17fa81f1c96c5"
    )
    v3_12 = ProbeWorld(num_materials=12, num_objects=60, image_size=32, probes=3, distractors=3)
    assert _digest(v3_12.generate(64)) == "efed3b403bbb80da"
    assert _digest(SyntheticWorld(num_objects=48, image_size=32, seed=1).generate(100)) == (
        "c69ac898dbae1ee7"
    )
    w = ProbeWorld(num_objects=48, image_size=32, seed=3)
    assert w.limits(20000)["material"]["vision"] == pytest.approx(0.42235)  # the same draws


def test_the_sim_worlds_cache_key_is_unchanged_at_block():
    pytest.importorskip("pybullet")
    pytest.importorskip("taxim")
    from convitac.data.worlds.sim.world import SimWorld

    assert SimWorld(num_objects=24, image_size=32, cache="unused").key() == "bb43b8743a9fc28b"
    other = SimWorld(num_objects=24, image_size=32, cache="unused", shared="most").key()
    strong = SimWorld(num_objects=24, image_size=32, cache="unused", feel_strength=3.0).key()
    assert len({other, strong, "bb43b8743a9fc28b"}) == 3


@pytest.mark.parametrize("level", SHARED_LEVELS)
def test_each_level_against_a_monte_carlo_estimate_from_its_own_samples(level):
    """From generated samples (one object in view): the touched object's appearance and feel
    class, read off the factors through the samples' object ids; the best rule's accuracy and the
    plug-in mutual information match the level's stated bits and limits, and the limits' own
    sampler agrees."""
    bits, vision, touch = EXPECTED[level]
    w = ProbeWorld(num_objects=160, image_size=16, distractors=0, probes=1, single_probe_prob=1.0,
                   shared=level)  # fmt: skip
    ds = w.generate(3000)
    obj = torch.tensor([int(o[3:]) for o in ds.object_ids])
    app, feel = w.object_appearance[obj], w.object_feel[obj]
    mat = torch.as_tensor(ds.labels["material"])
    assert torch.equal(mat, w.object_material[obj])
    acc = cross_fitted({"vision": app, "touch": feel, "both": mat}, mat)
    assert acc["vision"] == pytest.approx(vision, abs=acc["error_vision"] + 0.01)
    assert acc["touch"] == pytest.approx(touch, abs=acc["error_touch"] + 0.01)
    assert acc["both"] == 1.0
    assert mutual_information_bits(app, feel) == pytest.approx(bits, abs=0.03)
    assert shared_bits(8, level) == bits
    info = w.shared_information(60_000)
    assert info["shared_bits"] == pytest.approx(bits) and info["material_bits"] == 3.0
    assert info["pair_bits"] == pytest.approx(bits, abs=0.01)
    lim = w.limits(60_000)
    assert lim["material"]["vision"] == pytest.approx(vision, abs=0.01)
    assert lim["material"]["touch"] == pytest.approx(touch, abs=0.01)
    # hardness and roughness need both modalities below `all`
    need_both = level != "all"
    for task in ("hardness", "roughness"):
        assert (lim[task]["vision"] < 0.52) == need_both and (
            lim[task]["touch"] < 0.52
        ) == need_both


def test_the_shared_class_is_what_both_classes_determine():
    m = torch.arange(400) % 8
    for level in SHARED_LEVELS:
        f = object_factors(m, 8, level, seed=1)
        for cls in (f.appearance, f.feel):  # the shared class is a function of each
            for c in cls.unique():
                assert len(f.shared[cls == c].unique()) == 1
        # each material's objects get balanced prints where a level draws them
        for mat in range(8):
            counts = torch.bincount(f.appearance[m == mat])
            assert counts[counts > 0].max() - counts[counts > 0].min() <= 1


def test_an_ambiguous_camera_shares_less_than_the_factors():
    """With distractors and two probes the camera does not always say which object is felt:
    one frame pair shares less than the shared bits."""
    w = ProbeWorld(num_objects=160, image_size=16, shared="most")
    info = w.shared_information(60_000)
    assert info["shared_bits"] == 2.0 and 1.0 < info["pair_bits"] < 1.95


def test_stage1_ceiling_against_an_oracle_encoder_from_the_generative_factors():
    """An encoder that embeds each frame as its shared class (a simplex vertex, both modalities
    alike) scores the ceiling's NT-Xent at a small temperature, and its retrieval, ties broken by
    tiny noise, the ceiling's top-1s on average."""
    w = ProbeWorld(num_objects=160, image_size=16, distractors=0, probes=1, single_probe_prob=1.0,
                   shared="most")  # fmt: skip
    ds = w.generate(1200)
    val = np.flatnonzero(w.object_split[[int(o[3:]) for o in ds.object_ids]].numpy() == 1)
    shared = w.shared_classes([ds.object_ids[i] for i in val])
    mat = torch.as_tensor(ds.labels["material"][val])
    ceiling = stage1_ceiling(shared, mat)
    n, c = len(val), int(shared.max()) + 1
    simplex = torch.eye(c) - 1.0 / c  # c vertices of a regular simplex, centred
    z = simplex[shared]
    assert float(NTXentLoss(0.02)(z, z)) == pytest.approx(ceiling["nt_xent"], abs=1e-3)
    assert ceiling["nt_xent_chance"] == pytest.approx(math.log(2 * n - 1))
    g = torch.Generator().manual_seed(0)
    inst, lab = [], []
    for _ in range(200):
        zv = z + 1e-4 * torch.randn(z.shape, generator=g)
        zt = z + 1e-4 * torch.randn(z.shape, generator=g)
        inst.append(_retrieval_top1(zv, zt))
        lab.append(_retrieval_top1(zv, zt, mat))
    assert np.mean(inst) == pytest.approx(ceiling["top1"], rel=0.1)
    assert np.mean(lab) == pytest.approx(ceiling["label_top1"], abs=0.02)
    assert ceiling["label_top1"] == pytest.approx(0.5, abs=0.03)  # (b, i) known, j not
    assert captured(ceiling["nt_xent"], ceiling["nt_xent_chance"], ceiling["nt_xent"]) == 1.0
    assert captured(5.0, 5.0, 5.0) is None  # nothing shared: nothing to capture


def test_the_config_reaches_the_world():
    cfg = build_config("demo", {"synthetic.shared": "most", "synthetic.contact": "single"})
    w = world_from_config(cfg.data, cfg.synthetic)
    assert w.shared == "most" and w.distractors == 0 and w.probes == 1
    assert w.single_probe_prob == 1.0
    with pytest.raises(UserError, match="synthetic.shared"):
        validate(build_config("demo", {"synthetic.shared": "half"}))
    with pytest.raises(UserError, match="world v2"):
        SyntheticWorld(num_objects=48, image_size=32, shared="most")


def test_data_limits_prints_the_shared_bits_and_the_ceiling(capsys):
    from convitac.cli import main

    rc = main(["data", "limits", "--config", "demo", "--synthetic.shared", "most",
               "--synthetic.contact", "single", "--scenes", "20000", "--val-size", "600"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0
    assert "both determine 2.00 bits" in out and "share 2.000 bits" in out
    c = stage1_ceiling(torch.arange(600) % 8 // 2, torch.arange(600) % 8)
    assert f"val NT-Xent {c['nt_xent']:.4f}" in out and "same-material top-1 0.500" in out
    assert "warning: one modality alone" not in out


def test_data_limits_says_where_one_modality_alone_solves_a_task(capsys):
    from convitac.cli import main
    from convitac.cli.data import single_modality_solves

    row = {"vision": 0.5, "touch": 1.0, "both": 1.0, "error_vision": 0.01, "error_touch": 0.0}
    assert single_modality_solves({"material": row}) == [("material", "touch")]
    assert single_modality_solves({"material": {**row, "touch": 0.5}}) == []
    rc = main(["data", "limits", "--config", "demo", "--synthetic.shared", "all",
               "--scenes", "5000", "--val-size", "64"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and "warning: one modality alone reaches" in out and "material (touch)" in out
