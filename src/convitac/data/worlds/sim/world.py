"""The sim world: a 3-D scene on a table seen by a camera, touched by a GelSight.

Materials, object splits, scene composition and the limits estimator are the procedural world's
(:class:`~convitac.data.worlds.procedural.SyntheticWorld`, one sensor, ``felt`` hardness and
roughness); what differs is the rendering:

* the camera is pybullet's CPU renderer looking at the touched object and ``distractors`` others
  (the first a confuser with ``confuser_prob``: the touched block's other appearance), with the
  sensor's housing approaching and pressing; the viewpoint, light, colour balance and noise change
  per sample;
* the tactile frames are Taxim's optical model of a real GelSight (or GelSight Mini, per sample)
  on the contact height map, which comes from ray casting the object's mesh along the contact
  normal plus the feel's micro-geometry in the object's frame; a soft material yields to the same
  travel with a shallower, smoother indentation.

``nuisance`` scales every per-sample nuisance (viewpoint, light, colour, approach tilt and aim,
sensor roll, calibration choice, noise); it is the difficulty knob, set on val (README).

Samples are rendered in chunks of :data:`SIM_CHUNK`, each a deterministic function of the world's
settings and its index, written to ``<root>/<hash of the settings>`` (the root is
``synthetic.cache``, default ``~/.cache/convitac/sim``) atomically, so generation resumes after a kill
and runs in ``workers`` processes; training reads the cached chunks.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from convitac.data.worlds.procedural import SyntheticWorld
from convitac.data.worlds.sim import assets
from convitac.errors import UserError

SIM_CHUNK = 32  # samples per rendering chunk; part of the determinism contract
EXTRA = "sim"  # pip install 'convitac[sim]'


def require_sim() -> None:
    """pybullet, Taxim (JAX) and trimesh, or a message naming the extra to install."""
    import importlib

    for name in ("pybullet", "taxim", "trimesh", "jax"):
        try:
            importlib.import_module(name)
        except ModuleNotFoundError:
            raise UserError(
                f"the sim world needs the {name!r} package: pip install 'convitac[{EXTRA}]' "
                "(pybullet, taxim[jax-cpu], trimesh)"
            ) from None


class SimWorld(SyntheticWorld):
    """The sim world (see the module docstring). Arguments as :class:`SyntheticWorld`, plus:

    Args:
        nuisance: scale of the per-sample nuisances (0: a fixed camera, light and sensor).
        urdf_share: share of objects that are pybullet_data ``random_urdfs`` meshes.
        cache: root of the chunk cache; chunks go to ``<root>/<hash of the settings>``, so a
            root can hold several worlds (``None``: ``~/.cache/convitac/sim``).
        workers: processes rendering missing chunks.
        progress: a progress bar while rendering.
    """

    version = "sim"
    chunk = SIM_CHUNK

    def __init__(
        self,
        *args: Any,
        nuisance: float = 1.0,
        urdf_share: float = 0.25,
        feel_strength: float = 1.0,
        cache: str | None = None,
        workers: int = 1,
        progress: bool = True,
        **kwargs: Any,
    ) -> None:
        require_sim()
        if args:
            raise TypeError("SimWorld takes keyword arguments only (workers rebuild it from them)")
        super().__init__(**kwargs)
        self._kwargs = {
            **kwargs,
            "nuisance": nuisance,
            "urdf_share": urdf_share,
            "feel_strength": feel_strength,
        }
        if self.image_size < 32:
            raise UserError(f"the sim world renders at >= 32 px, got image_size {self.image_size}")
        if not 0 <= nuisance <= 2:
            raise UserError(f"synthetic.nuisance must be in [0, 2], got {nuisance}")
        if not 0 < feel_strength <= 10:
            raise UserError(f"synthetic.feel_strength must be in (0, 10], got {feel_strength}")
        self.nuisance, self.urdf_share, self.feel_strength = nuisance, urdf_share, feel_strength
        self.workers, self.progress = max(1, workers), progress
        self.specs = assets.draw_objects(self.num_objects, self.seed, urdf_share)
        size = torch.tensor([s.size for s in self.specs])
        self._object_mass = (size / 0.045) ** 2  # the grip's weight term: bigger is heavier
        self.object_radius = 0.13 + 0.07 * (size - 0.028) / 0.017  # the limits' size bins
        ref = torch.Generator().manual_seed(12345)
        o = torch.randint(self.num_objects, (4096,), generator=ref)
        travel = self.depth_range[0] + (self.depth_range[1] - self.depth_range[0]) * torch.rand(
            4096, generator=ref
        )
        self._grasp_tau = float(self._grip_margin(o, travel).median())
        # chunks of other settings never mix: they live under the root in a folder per settings
        self.cache_root = Path(cache) if cache else default_cache()
        self.cache = self.cache_root / self.key()

    depth_range = (1.4, 2.8)  # press travel (mm) at the last tactile frame (past the gel's dome)

    # ---- identity and cache ---------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        """Everything the pixels and labels depend on (the cache key hashes it)."""
        return {
            "format": 1,
            "seed": self.seed,
            "num_materials": self.num_materials,
            "num_objects": self.num_objects,
            "image_size": self.image_size,
            "vision_frames": self.vision_frames,
            "touch_frames": self.touch_frames,
            "distractors": self.distractors,
            "confuser_prob": self.confuser_prob,
            "noise": self.noise,
            "label_noise": self.label_noise,
            "nuisance": self.nuisance,
            "urdf_share": self.urdf_share,
            "splits": [self.test_fraction, self.val_fraction, self.split_seed],
            # keys past today's only when set, so today's worlds keep their caches
            **({"shared": self.shared} if self.shared != "block" else {}),
            **({"feel_strength": self.feel_strength} if self.feel_strength != 1.0 else {}),
        }

    def key(self) -> str:
        blob = json.dumps(self.settings(), sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    def _chunk_file(self, index: int) -> Path:
        return self.cache / f"chunk_{index:05d}.npz"

    # ---- scenes ---------------------------------------------------------------------------
    def _grip_margin(self, obj: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Felt friction x press travel x (1 + softness) - weight (the object's size)."""
        soft = 1.0 - self.materials.hardness[self.object_material[obj]].float()
        friction = 0.4 + 0.5 * self.materials.roughness[self.object_material[obj]].float()
        return friction * depth * (1 + 0.6 * soft) - 0.7 * self._object_mass[obj]

    def scene_specs(self, chunk_index: int) -> tuple[list[Any], dict[str, np.ndarray]]:
        """The chunk's scenes and labels: composition by the procedural world's sampler, the
        nuisances per sample from the world's seed and the sample's index."""
        from convitac.data.worlds.sim.scene import SceneSpec

        g = torch.Generator().manual_seed(self.seed * 1_000_003 + chunk_index * 7 + 23)
        obj = self._touched_objects(chunk_index)
        mat = self.object_material[obj]
        d_mat = self.sample_scene_materials(g, mat)
        split = self.object_split[obj][:, None].expand_as(d_mat)
        size = self._pool_size[split, d_mat]
        pick = (torch.rand(d_mat.shape, generator=g) * size).long()
        other = self._pool[split, d_mat, pick]
        for i in range(len(obj)):  # one physical object is in one place: no object twice
            used = {int(obj[i])}
            for j in range(other.shape[1]):
                s_, m_ = int(split[i, j]), int(d_mat[i, j])
                for step in range(int(size[i, j])):
                    candidate = int(self._pool[s_, m_, (int(pick[i, j]) + step) % int(size[i, j])])
                    if candidate not in used:
                        other[i, j] = candidate
                        break
                used.add(int(other[i, j]))
        lo, hi = self.depth_range
        travel = lo + (hi - lo) * torch.rand(len(obj), generator=g)
        grasp = (self._grip_margin(obj, travel) > self._grasp_tau).long()
        flip = torch.rand(len(obj), generator=g) < self.label_noise
        grasp = torch.where(flip, 1 - grasp, grasp)
        mt, k = self.materials, self.nuisance
        specs = []
        for i in range(len(obj)):
            rng = np.random.default_rng([self.seed, chunk_index, i, 29])
            objects = (int(obj[i]), *(int(x) for x in other[i]))
            n = len(objects)
            angles = rng.uniform(0, 2 * math.pi) + np.arange(n - 1) * 2 * math.pi / max(n - 1, 1)
            radii = rng.uniform(0.085, 0.12, n - 1)
            positions = ((0.0, 0.0),) + tuple(
                (float(r * math.cos(a)), float(r * math.sin(a)))
                for r, a in zip(radii, angles, strict=True)
            )
            tilt = math.radians(25 * min(k, 1.5)) * math.sqrt(rng.random())
            az = rng.uniform(0, 2 * math.pi)
            approach = (
                math.sin(tilt) * math.cos(az),
                math.sin(tilt) * math.sin(az),
                -math.cos(tilt),
            )
            light = rng.normal(0, 1, 3)
            light[2] = abs(light[2]) + 1.0 / max(k, 0.25)
            specs.append(
                SceneSpec(
                    objects=objects,
                    appearances=tuple(int(self.object_appearance[o]) for o in objects),
                    feel=int(self.object_feel[obj[i]]),
                    positions=positions,
                    yaws=tuple(float(x) for x in rng.uniform(0, 2 * math.pi, n)),
                    approach=approach,
                    offset=tuple(float(x) for x in rng.uniform(-0.35, 0.35, 2) * min(k, 1)),  # type: ignore[arg-type]
                    sensor_roll=float(rng.uniform(0, 2 * math.pi) * min(k, 1)),
                    travel_mm=float(travel[i]),
                    calibration="gelsight_mini" if k > 0 and rng.random() < 0.5 else "gelsight",
                    camera=(
                        float(rng.uniform(-math.pi, math.pi) * min(k, 1) - math.pi / 2),
                        float(math.radians(50 + rng.uniform(-15, 15) * k)),
                        float(0.34 + rng.uniform(-0.04, 0.04) * k),
                    ),
                    target_jitter=tuple(float(x) for x in rng.uniform(-0.02, 0.02, 2) * k),  # type: ignore[arg-type]
                    light=tuple(float(x) for x in light),  # type: ignore[arg-type]
                    colour=(
                        *(float(x) for x in 1 + rng.uniform(-0.12, 0.12, 3) * k),
                        float(rng.uniform(-0.06, 0.06) * k),
                    ),  # type: ignore[arg-type]
                    noise=float(self.noise * (1 + 0.5 * rng.random() * k)),
                    seed=int(rng.integers(2**31)),
                )
            )
        labels = {
            "material": mat.numpy(),
            "hardness": mt.hardness[mat].numpy(),
            "roughness": mt.roughness[mat].numpy(),
            "grasp": grasp.numpy(),
            "object": obj.numpy(),
        }
        return specs, labels

    # ---- rendering --------------------------------------------------------------------------
    def _render_chunk(self, chunk_index: int) -> dict[str, Any]:
        """The chunk from the cache (rendered and stored first when it is not there)."""
        path = self._chunk_file(chunk_index)
        if not path.is_file():
            self.render_chunks([chunk_index])
        with np.load(path) as z:
            out = {k: z[k] for k in z.files if not k.startswith("meta_")}
            meta = {k[5:]: list(z[k]) for k in z.files if k.startswith("meta_")}
        out["meta"] = meta
        return out

    def render_chunk(self, chunk_index: int, swap: str | None = None) -> dict[str, Any]:
        """Render one chunk in this process (``swap``: ``feel`` or ``appearance`` renders the same
        scenes with every feel, or every appearance, replaced by its block partner's)."""
        specs, labels = self.scene_specs(chunk_index)
        if swap == "feel":
            specs = [_replace(s, feel=s.feel ^ 1) for s in specs]
        elif swap == "appearance":
            specs = [_replace(s, appearances=tuple(a ^ 1 for a in s.appearances)) for s in specs]
        scene = _scene_for(self)
        frames = [
            render_sample(scene, s, self.vision_frames, self.touch_frames, self.feel_strength)
            for s in specs
        ]
        out: dict[str, Any] = {
            "vision": np.stack([f["vision"] for f in frames]),
            "touch": np.stack([f["touch"] for f in frames]),
            "tip_px": np.stack([f["contact_px"] for f in frames]),
            "contact_mask": np.stack([f["contact_mask"] for f in frames]),
            **labels,
            "meta": {
                "press_depth": [f["press_depth"] for f in frames],
                "contact_point": [f["contact_point"] for f in frames],
                "contact_normal": [f["contact_normal"] for f in frames],
                "calibration": [s.calibration for s in specs],
            },
        }
        return out

    def render_chunks(self, indices: list[int]) -> None:
        """Render the chunks missing from the cache (in ``workers`` processes), each stored
        atomically; a progress bar with rate and ETA; the measured samples/s at the end.

        One process renders a world at a time (a lock file in its cache directory): a second
        job that needs the same world, such as the other cell of ``tables --jobs 2``, waits and
        then reads the chunks instead of rendering them again beside the first."""
        if all(self._chunk_file(i).is_file() for i in indices):
            return
        self.cache.mkdir(parents=True, exist_ok=True)
        with _render_lock(self.cache, self.progress):
            self._render_missing(indices)

    def _render_missing(self, indices: list[int]) -> None:
        from convitac.progress import progress

        todo = [i for i in indices if not self._chunk_file(i).is_file()]
        if not todo:
            return
        (self.cache / "world.json").write_text(json.dumps(self.settings(), indent=1))
        t0 = time.perf_counter()
        bar = progress(
            total=len(todo) * self.chunk, desc="sim world", unit="sample", disable=not self.progress
        )
        if self.workers == 1:
            for i in todo:
                self._store(i, self.render_chunk(i))
                bar.update(self.chunk)
        else:
            import concurrent.futures
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(self.workers, mp_context=ctx) as pool:
                futures = [pool.submit(_render_and_store, self._state(), i) for i in todo]
                for f in concurrent.futures.as_completed(futures):
                    f.result()
                    bar.update(self.chunk)
        bar.close()
        seconds = time.perf_counter() - t0
        n = len(todo) * self.chunk
        self.last_rate = n / max(seconds, 1e-9)
        if self.progress:
            print(
                f"sim world: rendered {n} samples in {seconds:.0f} s ({self.last_rate:.1f} "
                f"samples/s, {self.workers} worker(s)) into {self.cache}"
            )

    def _store(self, index: int, chunk: dict[str, Any]) -> None:
        arrays = {k: v for k, v in chunk.items() if k != "meta"}
        for k, v in chunk["meta"].items():
            arrays[f"meta_{k}"] = np.asarray(v)
        path = self._chunk_file(index)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)

    def _state(self) -> dict[str, Any]:
        """What a worker process needs to rebuild this world."""
        return {"kwargs": self._kwargs, "cache": str(self.cache_root)}

    def generate(self, num_samples: int, start: int = 0) -> Any:
        """As :meth:`SyntheticWorld.generate`, from the chunk cache (missing chunks rendered
        first, in ``workers`` processes)."""
        first, last = start // self.chunk, (start + num_samples - 1) // self.chunk
        self.render_chunks(list(range(first, last + 1)))
        return super().generate(num_samples, start)

    def summary(self) -> str:
        head = super().summary().splitlines()
        head[0] = head[0].replace(
            "Synthetic visual-tactile world:",
            f"Sim visual-tactile world (pybullet camera, Taxim GelSight; nuisance {self.nuisance}):",
        )
        return "\n".join(head)


@contextlib.contextmanager
def _render_lock(cache: Path, progress: bool) -> Iterator[None]:
    """An exclusive ``flock`` on ``cache/.render.lock`` for as long as the block runs (released
    by the kernel if the process dies). Without ``fcntl`` (Windows) no lock is taken: renders of
    one world may then overlap, which costs time but no correctness (chunks are stored
    atomically and are bit-identical)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(cache / ".render.lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if progress:
                print(f"sim world: another process is rendering {cache}; waiting for it")
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def default_cache() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "convitac" / "sim"


def _replace(spec: Any, **changes: Any) -> Any:
    from dataclasses import replace

    return replace(spec, **changes)


_SCENES: dict[str, Any] = {}  # one pybullet scene per process and world


def _scene_for(world: SimWorld) -> Any:
    from convitac.data.worlds.sim.scene import SimScene

    key = world.key()
    if key not in _SCENES:
        _SCENES.clear()
        apps = world.object_appearance.tolist()
        textures = [(o, a ^ swap) for o, a in enumerate(apps) for swap in (0, 1)]
        _SCENES[key] = SimScene(world.specs, world.image_size, textures)
    return _SCENES[key]


def _render_and_store(state: dict[str, Any], index: int) -> int:
    """A worker's job: rebuild the world, render chunk ``index`` into the cache."""
    torch.set_num_threads(1)
    world = SimWorld(**state["kwargs"], cache=state["cache"], workers=1, progress=False)
    world._store(index, world.render_chunk(index))
    return index


def render_sample(
    scene: Any, spec: Any, nv: int, nt: int, feel_strength: float = 1.0
) -> dict[str, Any]:
    """One sample's camera and tactile frames, contact pixels, contact mask and press depths
    (``feel_strength`` scales the felt micro-geometry's height)."""
    from PIL import Image

    s = scene.size
    scene.place(spec)
    point, normal = scene.contact(spec)
    rng_v = np.random.default_rng([spec.seed, 1])
    rng_t = np.random.default_rng([spec.seed, 2])
    # --- camera: the housing approaches over the frames and presses in the last one
    vision, tips = [], []
    for t in range(nv):
        gap = 60.0 * (1 - t / max(nv - 1, 1)) if t < nv - 1 else -0.5
        img, px = scene.camera_frame(spec, point, normal, gap)
        x = img.astype(np.float64) / 255 * np.asarray(spec.colour[:3]) + spec.colour[3]
        x = x + rng_v.normal(0, spec.noise, x.shape)
        vision.append((np.clip(x, 0, 1) * 255).round().astype(np.uint8).transpose(2, 0, 1))
        tips.append(px)
    # --- touch: the height map once, then the press deepening over the frames
    h, w = max(s * 3 // 4, 8), s
    heights, local = scene.height_map(spec, point, normal, (h, w))
    family, hard = assets.feel_family(spec.feel)
    give = 1.0 if hard else 0.7  # a soft object yields: shallower and smoother for the travel
    micro = assets.micro_geometry(spec.feel, scene.specs[spec.objects[0]], local).reshape(h, w)
    hm = heights - give * feel_strength * micro * (heights < 9)
    hm = hm - hm.min()
    sensor = scene.taxim(spec.calibration)
    touch, depths = [], []
    for t in range(nt):
        depth = give * spec.travel_mm * ((t + 1) / nt) ** 2  # a light first touch, then deeper
        img = np.asarray(sensor.render(hm, with_shadow=False, press_depth=float(depth)))
        img = np.asarray(
            Image.fromarray((img * 255).astype(np.uint8)).resize((s, s), Image.Resampling.BILINEAR)
        )
        x = img.astype(np.float64) / 255 + rng_t.normal(0, spec.noise, img.shape)
        touch.append((np.clip(x, 0, 1) * 255).round().astype(np.uint8).transpose(2, 0, 1))
        depths.append(depth)
    contact = scene.contact_mask(spec.calibration, hm, depths[-1])  # the last frame's contact
    mask = Image.fromarray((contact * 255).astype(np.uint8)).resize((s, s))
    pos, orn = scene.p.getBasePositionAndOrientation(
        scene.colliders[spec.objects[0]], physicsClientId=scene.rays
    )
    inv_pos, inv_orn = scene.p.invertTransform(pos, orn)
    rot = np.asarray(scene.p.getMatrixFromQuaternion(inv_orn)).reshape(3, 3)
    return {
        "vision": np.stack(vision),
        "touch": np.stack(touch),
        "contact_px": np.asarray(tips, dtype=np.int64),
        "contact_mask": np.asarray(mask) > 127,
        "press_depth": np.asarray(depths, dtype=np.float32),
        "contact_point": (rot @ point + np.asarray(inv_pos)).astype(np.float32),
        "contact_normal": (rot @ normal).astype(np.float32),
    }
