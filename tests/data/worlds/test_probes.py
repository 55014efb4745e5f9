"""World v3: several probes, the touch from one; correspondence is the only way to the label."""

import numpy as np
import pytest
import torch

from convitac.data.worlds.probes import ProbeWorld
from convitac.errors import UserError


@pytest.fixture(scope="module")
def world():
    return ProbeWorld(num_objects=240, image_size=32, vision_frames=3, touch_frames=3, seed=5)


def _scenes(w, chunk=0):
    g = torch.Generator().manual_seed(w.seed * 1_000_003 + chunk * 7 + 13)
    return w.sample_scenes(g, w._touched_objects(chunk))


def test_deterministic_and_prefix_stable(world):
    a, b = world.generate(300), world.generate(40)
    assert np.array_equal(a.vision[:40], b.vision) and np.array_equal(a.touch[:40], b.touch)
    assert a.meta["onset"][:40] == b.meta["onset"]
    other = ProbeWorld(num_objects=240, image_size=32, vision_frames=3, touch_frames=3, seed=6)
    assert not np.array_equal(other.generate(40).vision, b.vision)


def test_the_touch_starts_at_the_active_probes_onset_and_the_tip_reaches_the_object(world):
    ch, sc = world._render_chunk(0), _scenes(world)
    touch = ch["touch"].astype(np.float64)
    flat = np.abs(touch - touch.mean(axis=(-1, -2), keepdims=True)).mean(axis=(2, 3, 4))  # (B, Nt)
    for i in range(64):
        on = int(sc.onset[i, 0])
        assert ch["meta"]["onset"][i] == on
        before, after = flat[i, :on], flat[i, on:]
        if len(before):
            assert before.max() < after.min(), (i, on, flat[i])  # no contact before the onset
        assert (np.diff(after) > 0).all(), (i, on, flat[i])  # contact grows with the press
        tip_y = ch["tip_px"][i, :, 1]
        assert abs(tip_y[on] - sc.contact[i, 0, 1].item() * 32) <= 2  # touching at the onset
        if on:
            assert tip_y[0] < tip_y[on]  # above the object before
    # onsets are distinct among the probes of a scene
    for i in range(len(sc.obj)):
        on = sc.onset[i][sc.probed[i]].tolist()
        assert len(set(on)) == len(on)
    assert 0.2 < sc.probed[:, 1].float().mean() < 0.4  # single_probe_prob 0.7


def test_swapping_feel_keeps_the_camera_and_swapping_appearance_keeps_the_touch(world):
    sc = _scenes(world)
    base = world.render(sc, 99)
    felt = world.render(world.swap_feel(sc), 99)
    seen = world.render(world.swap_appearance(sc), 99)
    assert np.array_equal(felt["vision"], base["vision"])  # bit-identical camera frames
    assert not np.array_equal(felt["touch"], base["touch"])
    assert np.array_equal(seen["touch"], base["touch"])  # bit-identical tactile frames
    assert not np.array_equal(seen["vision"], base["vision"])
    assert (felt["material"] != base["material"]).all() and (
        seen["material"] != base["material"]
    ).all()


def test_limits_every_task_needs_both_modalities(world):
    lim = world.limits(200_000)
    for task in ("material", "hardness", "roughness"):
        m = lim[task]
        assert m["vision"] <= 0.5 + m["error_vision"] and m["touch"] <= 0.5 + m["error_touch"]
        assert m["both"] == 1.0
    assert lim["material"]["vision"] < 0.45  # multi-probe scenes: not even the appearance is known
    g = lim["grasp"]
    assert g["both"] > g["touch"] > g["vision"] and g["both"] <= 0.9 + g["error_both"]


def test_with_one_probe_vision_alone_reads_the_appearance():
    w = ProbeWorld(num_objects=240, image_size=32, single_probe_prob=1.0, seed=5)
    m = w.limits(100_000)["material"]
    assert abs(m["vision"] - 0.5) <= m["error_vision"] and m["touch"] <= 0.5 + m["error_touch"]


def test_splits_are_pure_and_hold_ten_objects_per_material(world):
    from convitac.data.worlds.procedural import SPLITS

    sc = _scenes(world, 1)
    split = world.object_split
    assert (split[sc.slot_object] == split[sc.obj][:, None]).all()  # every object of a scene
    from convitac.config import SyntheticConfig

    default = ProbeWorld(num_objects=SyntheticConfig().num_objects)  # the shipped default
    for s in range(len(SPLITS)):
        counts = torch.bincount(default.object_material[default.object_split == s], minlength=8)
        assert counts.min() >= 10, (SPLITS[s], counts)


def test_within_class_variability_overlaps_neighbouring_classes(world):
    freq = world._pat_freq[world.materials.appearance[world.object_material]]
    per_object = freq * world.object_pat_scale
    classes = sorted(set(freq.tolist()))
    lo, hi = per_object[freq == classes[1]].min(), per_object[freq == classes[0]].max()
    assert hi > lo  # the spreads of two neighbouring classes overlap


def test_unequal_frame_counts_share_one_time_axis():
    w = ProbeWorld(num_objects=240, image_size=32, vision_frames=4, touch_frames=2, seed=1)
    ch, sc = w._render_chunk(0), _scenes(w)
    touch = ch["touch"].astype(np.float64)
    dev = np.abs(touch - touch.mean(axis=(-1, -2), keepdims=True)).mean(axis=(2, 3, 4))
    for i in range(32):
        on = int(sc.onset[i, 0])  # slot of 2 (the smaller count): touching from tactile frame on
        assert (dev[i, on:] > dev[i, :on].max(initial=0)).all()
        tip_y = ch["tip_px"][i, :, 1]  # the camera's 4 frames reach contact at frame 2 * on + 1
        assert abs(tip_y[2 * on + 1] - sc.contact[i, 0, 1].item() * 32) <= 2


def test_bad_settings_are_refused():
    with pytest.raises(UserError, match="needs at least 2 other objects"):
        ProbeWorld(num_objects=240, probes=3, distractors=1)


def test_the_gel_sees_the_object_end_on_the_side_the_probe_presses(world):
    from convitac.data.worlds.probes import EDGE_U

    ch, sc = world._render_chunk(0), _scenes(world)
    s = world.image_size
    col = (np.arange(s) + 0.5) / s * 2 - 1  # v, the gel's x axis, in [-1, 1]
    checked = 0
    for i in range(len(sc.obj)):
        mask = ch["contact_mask"][i]
        rot = abs(float(sc.rotation[i]))
        margin = EDGE_U + 1.2 * rot + 4 / s  # the line tilts with the sensor's rotation
        if int(sc.place[i, 0]) == 1:  # left edge: nothing of the object left of the line
            assert not mask[:, col < -margin].any()
            checked += 1
        elif int(sc.place[i, 0]) == 2:
            assert not mask[:, col > margin].any()
            checked += 1
    assert checked > 50
    # and where each probe of a scene presses differs
    for i in range(len(sc.obj)):
        places = sc.place[i][sc.probed[i]].tolist()
        assert len(set(places)) == len(places)


def test_properties_read_from_material_predictions(tmp_path, load_benchmark):
    """World v3: material m = 4b + 2i + j, hardness i ^ j, roughness i ^ j ^ (b % 2). Predicting
    m ^ 1 (the feel bit) flips both; m ^ 4 (the block) flips roughness only."""
    import json

    import numpy as np

    from convitac.data.worlds.materials import material_table

    mod = load_benchmark("properties_from_material")
    names = list(material_table(8, "paired").names)

    def run(predicted, name):
        confusion = np.zeros((8, 8), dtype=int)
        for m in range(8):
            confusion[m, predicted(m)] = 10
        d = tmp_path / name
        d.mkdir()
        (d / "eval.json").write_text(
            json.dumps({"task": "material", "class_names": names, "confusion": confusion.tolist()})
        )
        return mod.score(d)

    assert run(lambda m: m, "exact") == {"material": 1.0, "hardness": 1.0, "roughness": 1.0}
    assert run(lambda m: m ^ 1, "feel") == {"material": 0.0, "hardness": 0.0, "roughness": 0.0}
    assert run(lambda m: m ^ 4, "block") == {"material": 0.0, "hardness": 1.0, "roughness": 0.0}
    bad = tmp_path / "grasp"
    bad.mkdir()
    (bad / "eval.json").write_text(json.dumps({"task": "grasp"}))
    with pytest.raises(SystemExit, match="expected 'material'"):
        mod.score(bad)
