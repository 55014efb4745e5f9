import numpy as np
import pytest

from convitac.data.synthetic import CHUNK, SyntheticWorld, feel_alike, look_alike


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
    assert len(by_object) == 16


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


def test_distractors_include_the_feel_alike_confuser():
    w = SyntheticWorld(num_materials=8, num_objects=16, image_size=32, confuser_prob=1.0)
    d = w.render_debug(0)
    partner = np.array([feel_alike(int(m), 8) for m in d["material"]])
    assert (d["scene_material"][:, 1] == partner).all()
    assert (d["scene_material"][:, 1:] != d["material"][:, None]).all()


def _contact_area(frames):
    # pixels that differ clearly from the flat gel's median colour
    flat = np.median(frames.reshape(frames.shape[0], 3, -1), axis=2)[:, :, None, None]
    return (np.abs(frames.astype(int) - flat).max(1) > 25).mean((1, 2))


def test_touch_contact_grows_with_press_depth():
    w = SyntheticWorld(num_materials=8, num_objects=16, image_size=48, touch_frames=3, noise=0.0)
    ds = w.generate(64)
    areas = np.stack([_contact_area(ds.touch[:, k]) for k in range(3)], 1)  # (B, Nt)
    assert (areas[:, 2] > areas[:, 0]).mean() > 0.95
    assert areas[:, 2].mean() > 1.5 * areas[:, 0].mean()


def test_touch_depends_on_micro_geometry_not_appearance():
    w = SyntheticWorld(num_materials=8, num_objects=16, image_size=48, noise=0.0)
    ds = w.generate(512)
    spec = np.abs(np.fft.rfft2(ds.touch[:, -1].astype(float).mean(1) - 128))  # (B, H, W//2+1)
    mats = ds.labels["material"]
    mean = np.stack([spec[mats == m].mean(0) for m in range(8)])
    dist = lambda a, b: np.linalg.norm(mean[a] - mean[b])  # noqa: E731
    same_feel = np.mean([dist(m, feel_alike(m, 8)) for m in range(8)])
    diff_feel = np.mean([dist(m, look_alike(m, 8)) for m in range(8)])
    assert diff_feel > 1.5 * same_feel


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="num_materials must be even"):
        SyntheticWorld(num_materials=7)
    with pytest.raises(ValueError, match="num_objects"):
        SyntheticWorld(num_materials=8, num_objects=4)
    with pytest.raises(ValueError, match="distractors"):
        SyntheticWorld(distractors=5)


def test_summary_lists_materials(tiny_world):
    text = tiny_world.summary()
    assert "looks like" in text and "feels like" in text
    assert all(name in text for name in tiny_world.materials.names)
