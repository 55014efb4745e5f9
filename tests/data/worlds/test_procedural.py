import numpy as np
import pytest

from convitac.data.worlds.materials import VALID_MATERIALS, feel_alike, look_alike
from convitac.data.worlds.procedural import CHUNK, SPLITS, SyntheticWorld


def test_deterministic_for_a_seed_and_prefix_stable(tiny_world):
    a = tiny_world.generate(40)
    b = SyntheticWorld(**_kwargs(tiny_world)).generate(300)
    assert np.array_equal(a.vision, b.vision[:40]) and np.array_equal(a.touch, b.touch[:40])
    assert np.array_equal(a.labels["grasp"], b.labels["grasp"][:40])
    # an offset start gives the same samples as the full render
    c = tiny_world.generate(20, start=CHUNK - 10)
    full = tiny_world.generate(CHUNK + 10)
    assert np.array_equal(c.touch, full.touch[CHUNK - 10 :])


def _kwargs(w, **over):
    kw = dict(
        num_materials=w.num_materials,
        num_objects=w.num_objects,
        image_size=w.image_size,
        vision_frames=w.vision_frames,
        touch_frames=w.touch_frames,
        seed=w.seed,
    )
    kw.update(over)
    return kw


def test_different_seeds_differ(tiny_world):
    a = tiny_world.generate(16)
    b = SyntheticWorld(**_kwargs(tiny_world, seed=tiny_world.seed + 1)).generate(16)
    assert not np.array_equal(a.vision, b.vision)
    assert not np.array_equal(a.touch, b.touch)


def test_shapes_and_dtypes(tiny_data, tiny_world):
    assert tiny_data.vision.shape == (300, 2, 3, 32, 32) and tiny_data.vision.dtype == np.uint8
    assert tiny_data.touch.shape == (300, 2, 3, 32, 32) and tiny_data.touch.dtype == np.uint8


def test_label_balance(tiny_data):
    counts = np.bincount(tiny_data.labels["material"], minlength=8)
    assert counts.min() >= 0.8 * counts.mean()
    for task in ("hardness", "roughness", "grasp"):
        frac = tiny_data.labels[task].mean()
        assert 0.3 < frac < 0.7, (task, frac)


def test_material_is_consistent_per_object(tiny_data):
    by_object = {}
    for obj, m in zip(tiny_data.meta["object_id"], tiny_data.labels["material"], strict=True):
        by_object.setdefault(obj, set()).add(int(m))
    assert all(len(s) == 1 for s in by_object.values())
    assert len(by_object) == 24


def test_look_and_feel_alike_structure():
    w = SyntheticWorld(num_materials=8)
    mt = w.materials
    pairs = {(int(a), int(f)) for a, f in zip(mt.appearance, mt.feel, strict=True)}
    assert len(pairs) == 8  # (appearance, feel) identifies the material
    for m in range(8):
        la, fa = look_alike(m, 8), feel_alike(m, 8)
        assert la != m and fa != m and la != fa
        assert mt.appearance[la] == mt.appearance[m] and mt.feel[la] != mt.feel[m]
        assert mt.feel[fa] == mt.feel[m] and mt.appearance[fa] != mt.appearance[m]
        # hardness and roughness are felt: shared with the feel-alike
        assert mt.hardness[fa] == mt.hardness[m] and mt.roughness[fa] == mt.roughness[m]


def test_contact_point_is_on_the_labelled_object(tiny_world):
    d = tiny_world.render_debug(0)
    contact, centres, radius = d["contact"], d["centres"], d["radius"]
    dist = np.linalg.norm(contact[:, None, :] - centres, axis=2)  # (B, n_obj)
    assert (dist[:, 0] < radius[:, 0]).all()  # inside the touched object
    assert (dist[:, 1:] > radius[:, 1:]).all()  # outside every distractor
    assert (d["scene_material"][:, 0] == d["material"]).all()
    # the red sensor tip is visible at the contact point in the last camera frame
    s = tiny_world.image_size
    px = np.clip((contact * s).astype(int), 0, s - 1)
    rgb = d["vision"][np.arange(len(px)), -1, :, px[:, 1], px[:, 0]].astype(int)  # (B, 3)
    assert np.mean((rgb[:, 0] > 150) & (rgb[:, 1] < 110)) > 0.9


def test_confuser_shows_the_other_appearance_the_touch_allows():
    w = SyntheticWorld(num_materials=8, num_objects=24, image_size=32, confuser_prob=1.0)
    d = w.render_debug(0)
    app = w.materials.appearance.numpy()
    partner = np.array([feel_alike(int(m), 8) for m in d["material"]])
    # the confuser has the feel-alike's appearance (its own feel is random) ...
    assert (app[d["scene_material"][:, 1]] == app[partner]).all()
    # ... and whether it is the feel-alike itself or that appearance's other material is a coin
    is_partner = d["scene_material"][:, 1] == partner
    assert 0.35 < is_partner.mean() < 0.65


def test_scene_outside_the_touched_object_is_the_same_for_a_look_alike_pair():
    """What vision sees besides the touched object must not tell m from look_alike(m)."""
    w = SyntheticWorld(num_materials=8, num_objects=24, image_size=32, confuser_prob=0.9)
    import torch

    g = torch.Generator().manual_seed(0)
    app = w.materials.appearance
    for m in range(8):
        a = app[w.sample_scene_materials(g, torch.full((20000,), m))]
        b = app[w.sample_scene_materials(g, torch.full((20000,), look_alike(m, 8)))]
        for slot in range(a.shape[1]):
            ha = np.bincount(a[:, slot].numpy(), minlength=4) / len(a)
            hb = np.bincount(b[:, slot].numpy(), minlength=4) / len(b)
            assert np.abs(ha - hb).max() < 0.02, (m, slot, ha, hb)


@pytest.mark.slow  # make test-all: keeps make test within about 3 minutes
def test_limits_single_modality_at_most_half_everywhere():
    lim = SyntheticWorld().limits(400_000)
    m = lim["material"]
    assert m["vision"] <= 0.5 + m["error_vision"] and m["touch"] <= 0.5 + m["error_touch"]
    assert m["both"] == 1.0
    assert lim["hardness"]["touch"] == 1.0 and lim["roughness"]["touch"] == 1.0
    for k in VALID_MATERIALS:
        for d in range(4):
            for p in (0.0, 0.5, 1.0):
                w = SyntheticWorld(
                    num_materials=k, num_objects=3 * k, distractors=d, confuser_prob=p
                )
                m = w.limits(400_000)["material"]
                assert m["vision"] <= 0.5 + m["error_vision"], (k, d, p, m)
                assert m["touch"] <= 0.5 + m["error_touch"], (k, d, p, m)


def test_limits_detect_a_leak():
    """The limit estimator is not blind: the old chain confuser (a-1 for 2a, a+1 for 2a+1) leaks."""
    import torch

    w = SyntheticWorld(num_materials=8, num_objects=24, confuser_prob=1.0)

    def chain_confuser(g, mat):
        d = torch.randint(8, (len(mat), w.distractors), generator=g)
        d[:, 0] = torch.where(mat % 2 == 0, mat - 2, mat + 2) % 8  # appearance a-1 or a+1
        return d

    w.sample_scene_materials = chain_confuser  # type: ignore[method-assign]
    assert w.limits(100_000)["material"]["vision"] > 0.7


def test_no_held_out_object_appears_in_a_training_scene():
    w = SyntheticWorld(num_materials=8, num_objects=40, image_size=32, distractors=3)
    split = w.object_split.numpy()
    for c in range(3):
        d = w.render_debug(c)
        scene_split = split[d["scene_object"]]  # (B, 1 + distractors)
        assert (scene_split == scene_split[:, :1]).all()
    ds = w.generate(600)
    idx = w.split_indices(ds)
    objs = {s: set(np.array(ds.object_ids)[idx[s]]) for s in SPLITS}
    assert all(objs[s] for s in SPLITS)
    assert not (
        objs["train"] & objs["val"] or objs["train"] & objs["test"] or objs["val"] & objs["test"]
    )
    # stratified: every split holds every material, in equal numbers of objects
    for i, _ in enumerate(SPLITS):
        counts = np.bincount(w.object_material.numpy()[split == i], minlength=8)
        assert counts.min() == counts.max() >= 1


def test_hardness_and_roughness_are_different_felt_labels_for_every_size():
    for k in VALID_MATERIALS:
        mt = SyntheticWorld(num_materials=k, num_objects=3 * k).materials
        h, r = mt.hardness.numpy(), mt.roughness.numpy()
        assert not np.array_equal(h, r) and not np.array_equal(h, 1 - r), k
        assert 0.3 <= h.mean() <= 0.7 and 0.3 <= r.mean() <= 0.7
        for m in range(k):  # felt: shared with the feel-alike, and each appearance has both values
            assert h[feel_alike(m, k)] == h[m] and r[feel_alike(m, k)] == r[m]
            assert h[look_alike(m, k)] != h[m] and r[look_alike(m, k)] != r[m]


def test_meta_carries_the_ground_truth_contact(tiny_world):
    ds = tiny_world.generate(64)
    d = tiny_world.render_debug(0)
    s = tiny_world.image_size
    tips = np.stack(ds.meta["contact_px"])  # (B, Nv, 2)
    assert tips.shape == (64, tiny_world.vision_frames, 2)
    assert np.array_equal(tips[:, -1], np.clip((d["contact"][:64] * s).astype(int), 0, s - 1))
    assert (tips[:, 0, 1] <= tips[:, -1, 1]).all()  # the sensor descends
    masks = np.stack(ds.meta["contact_mask"])  # (B, H, W)
    assert masks.shape == (64, s, s) and masks.dtype == bool
    area = masks.mean((1, 2))
    assert (area > 0.02).all() and (area < 0.9).all()
    # the tactile image differs from the flat gel inside the mask more than outside it
    frame = ds.touch[:, -1].astype(float)
    flat = np.median(frame.reshape(64, 3, -1), axis=2)[:, :, None, None]
    diff = np.abs(frame - flat).mean(1)
    assert np.mean([diff[i][masks[i]].mean() > diff[i][~masks[i]].mean() for i in range(64)]) > 0.9


def _contact_area(frames):
    # pixels that differ clearly from the flat gel's median colour
    flat = np.median(frames.reshape(frames.shape[0], 3, -1), axis=2)[:, :, None, None]
    return (np.abs(frames.astype(int) - flat).max(1) > 25).mean((1, 2))


def test_touch_contact_grows_with_press_depth():
    w = SyntheticWorld(num_materials=8, num_objects=24, image_size=48, touch_frames=3, noise=0.0)
    ds = w.generate(64)
    areas = np.stack([_contact_area(ds.touch[:, k]) for k in range(3)], 1)  # (B, Nt)
    assert (areas[:, 2] > areas[:, 0]).mean() > 0.95
    assert areas[:, 2].mean() > 1.5 * areas[:, 0].mean()


def test_touch_depends_on_micro_geometry_not_appearance():
    w = SyntheticWorld(num_materials=8, num_objects=24, image_size=48, noise=0.0)
    ds = w.generate(512)
    spec = np.abs(np.fft.rfft2(ds.touch[:, -1].astype(float).mean(1) - 128))  # (B, H, W//2+1)
    mats = ds.labels["material"]
    mean = np.stack([spec[mats == m].mean(0) for m in range(8)])
    dist = lambda a, b: np.linalg.norm(mean[a] - mean[b])  # noqa: E731
    same_feel = np.mean([dist(m, feel_alike(m, 8)) for m in range(8)])
    diff_feel = np.mean([dist(m, look_alike(m, 8)) for m in range(8)])
    assert diff_feel > 1.5 * same_feel


def test_bad_parameters_are_rejected():
    for k in (4, 6, 7, 10, 20):
        with pytest.raises(ValueError, match="num_materials must be one of"):
            SyntheticWorld(num_materials=k)
    with pytest.raises(ValueError, match="too few for"):
        SyntheticWorld(num_materials=8, num_objects=16)  # 2 objects per material, 3 splits
    with pytest.raises(ValueError, match="num_objects"):
        SyntheticWorld(num_materials=8, num_objects=4)
    with pytest.raises(ValueError, match="distractors"):
        SyntheticWorld(distractors=5)


def test_summary_lists_materials(tiny_world):
    text = tiny_world.summary()
    assert "looks like" in text and "feels like" in text
    assert all(name in text for name in tiny_world.materials.names)
