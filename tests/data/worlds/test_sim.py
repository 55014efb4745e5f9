"""The sim world: deterministic chunks, pure splits, consistent meta, and pixels that obey the
limits (swapping feel leaves the camera bit-identical, swapping appearance the sensor)."""

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("taxim")

from convitac.data.worlds.sim.world import SimWorld  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return SimWorld(
        num_objects=24, image_size=32, vision_frames=3, touch_frames=3, seed=2,
        cache=str(tmp_path_factory.mktemp("simcache")), progress=False, urdf_share=0.5,
    )  # fmt: skip


@pytest.fixture(scope="module")
def chunk(world):
    return world.render_chunk(0)


def test_shapes_labels_and_a_deterministic_cache(world, chunk):
    ds = world.generate(40)  # chunks 0 and 1, stored in the cache
    assert ds.vision.shape == (40, 3, 3, 32, 32) and ds.touch.shape == (40, 3, 3, 32, 32)
    assert np.array_equal(ds.vision[:32], chunk["vision"]) and np.array_equal(
        ds.touch[:32], chunk["touch"]
    )
    again = SimWorld(**world._kwargs, cache=str(world.cache_root), progress=False).render_chunk(1)
    stored = np.load(world.cache / "chunk_00001.npz")
    assert np.array_equal(stored["vision"], again["vision"])  # same bytes, rendered twice
    assert np.array_equal(stored["touch"], again["touch"])
    assert set(ds.meta) >= {
        "contact_px",
        "contact_mask",
        "press_depth",
        "contact_point",
        "contact_normal",
    }


@pytest.mark.slow  # make test-all: keeps make test within about 3 minutes
def test_one_cache_root_keeps_worlds_of_other_settings_apart(world, chunk):
    other = SimWorld(
        **{**world._kwargs, "nuisance": 0.5}, cache=str(world.cache_root), progress=False
    )
    assert other.cache != world.cache and other.cache.parent == world.cache.parent
    assert not (other.cache / "chunk_00000.npz").exists()  # not the other world's frames
    assert not np.array_equal(other.render_chunk(0)["vision"], chunk["vision"])


def test_a_fresh_scene_renders_the_same_bytes(world, chunk):
    from convitac.data.worlds.sim import world as sim_world

    sim_world._SCENES.clear()  # a new pybullet scene, objects built in another order
    world.render_chunk(1)
    again = world.render_chunk(0)
    assert np.array_equal(again["vision"], chunk["vision"]) and np.array_equal(
        again["touch"], chunk["touch"]
    )


@pytest.mark.slow
def test_two_worker_processes_write_the_same_bytes(world, tmp_path):
    other = SimWorld(**world._kwargs, cache=str(tmp_path / "c"), workers=2, progress=False)
    other.render_chunks([0, 1])
    for i in (0, 1):
        a = np.load(other.cache / f"chunk_{i:05d}.npz")
        b = world._render_chunk(i)
        assert np.array_equal(a["vision"], b["vision"]) and np.array_equal(a["touch"], b["touch"])


def test_swapping_feel_keeps_the_camera_and_swapping_appearance_keeps_the_sensor(world, chunk):
    felt = world.render_chunk(0, swap="feel")
    seen = world.render_chunk(0, swap="appearance")
    assert np.array_equal(felt["vision"], chunk["vision"])  # bit-identical camera frames
    assert not np.array_equal(felt["touch"], chunk["touch"])
    assert np.array_equal(seen["touch"], chunk["touch"])  # bit-identical tactile frames
    assert not np.array_equal(seen["vision"], chunk["vision"])


def test_press_deepens_and_the_contact_is_where_the_sensor_is(world, chunk):
    depth = np.asarray(chunk["meta"]["press_depth"])
    assert (np.diff(depth, axis=1) > 0).all()  # press depth grows over the tactile frames
    touch = chunk["touch"].astype(np.float64)
    first, last = touch[:, 0], touch[:, -1]
    grew = np.abs(last - first).mean(axis=(1, 2, 3))
    assert (grew > 0.5).mean() > 0.8  # the image changes as the press deepens
    assert chunk["contact_mask"].any(axis=(1, 2)).mean() >= 0.9  # the last frame presses
    # the contact pixel is on the sensor housing in the last camera frame (segmentation)
    from convitac.data.worlds.sim.world import _scene_for

    scene = _scene_for(world)
    specs, _ = world.scene_specs(0)
    hits = 0
    for spec, px in zip(specs[:12], chunk["tip_px"][:12], strict=True):
        scene.place(spec)
        point, normal = scene.contact(spec)
        seg = scene.segmentation(spec, point, normal, -0.5)
        x, y = px[-1]
        window = seg[max(0, y - 2) : y + 3, max(0, x - 2) : x + 3]
        hits += int(
            (window == scene.sensor).any() or (window == scene.bodies[spec.objects[0]]).any()
        )
    assert hits >= 10


def test_splits_are_pure(world):
    sc = world.scene_specs(0)[0]
    split = world.object_split.numpy()
    for spec in sc:
        assert len({split[o] for o in spec.objects}) == 1


def test_limits_single_modality_at_most_half(world):
    lim = world.limits(100_000)["material"]
    assert lim["vision"] <= 0.5 + lim["error_vision"] and lim["touch"] <= 0.5 + lim["error_touch"]


def test_the_missing_extra_is_named(monkeypatch):
    import sys

    from convitac.config import build_config
    from convitac.data import world_from_config
    from convitac.errors import UserError

    monkeypatch.setitem(sys.modules, "pybullet", None)  # as if it were not installed
    cfg = build_config("sim")
    with pytest.raises(
        UserError, match=r"needs the 'pybullet' package: pip install 'convitac\[sim\]'"
    ):
        world_from_config(cfg.data, cfg.synthetic)


def test_two_jobs_that_need_one_world_render_it_once(world, tmp_path, monkeypatch):
    """The second caller waits on the cache's lock, then finds the chunk and renders nothing."""
    import threading
    import time

    calls = []

    def fake_render(self, index, swap=None):
        calls.append(index)
        time.sleep(0.3)  # long enough for the other thread to arrive while this one holds the lock
        return {"vision": np.zeros(2, np.uint8), "meta": {}}

    monkeypatch.setattr(SimWorld, "render_chunk", fake_render)
    a = SimWorld(**world._kwargs, cache=str(tmp_path), progress=False)
    b = SimWorld(**world._kwargs, cache=str(tmp_path), progress=False)
    threads = [threading.Thread(target=w.render_chunks, args=([0],)) for w in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [0]
    assert a._chunk_file(0).is_file()
