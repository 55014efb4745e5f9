"""One process's pybullet scene and Taxim sensor: cameras, the sensor body, height maps, optics.

pybullet renders on the CPU (``ER_TINY_RENDERER``, no OpenGL); Taxim (JAX on the CPU) turns a
contact height map into a GelSight image with the optics calibrated on a real GelSight or GelSight
Mini. Objects are built once per process and moved into place for each sample; everything a
render depends on comes from the :class:`SceneSpec` it is given, so the same spec gives the same
bytes in any process.

Geometry conventions: metres in the scene, millimetres on the gel. The gel is 18.9 x 14.2 mm (a
GelSight's 640 x 480 pixels at 0.0295 mm), rendered at ``(3 S / 4) x S`` pixels and resized to
``S x S`` like any 4:3 sensor image. A height map holds, per gel pixel, how far the object surface
lies beyond its closest point along the sensor's axis (mm); Taxim presses it ``press_depth`` mm
into the gel, whose own dome (about 1.4 mm) means first contact needs some travel.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from convitac.data.worlds.sim import assets

GEL_W_MM, GEL_H_MM = 18.88, 14.16
RAY_START_M = 0.03  # rays start this far outside the contact point, along the normal


@dataclass(frozen=True)
class SceneSpec:
    """Everything one sample's renders depend on (drawn by the world's sampler)."""

    objects: tuple[int, ...]  # object indices: the touched one first
    appearances: tuple[int, ...]  # appearance class of each object
    feel: int  # feel class of the touched object
    positions: tuple[tuple[float, float], ...]  # x, y on the table (m)
    yaws: tuple[float, ...]
    approach: tuple[float, float, float]  # unit vector from the sensor to the object (world)
    offset: tuple[float, float]  # where on the object's top the sensor aims (share of its size)
    sensor_roll: float  # rotation of the gel about its axis
    travel_mm: float  # press travel at the last tactile frame
    calibration: str  # "gelsight" | "gelsight_mini"
    camera: tuple[float, float, float]  # azimuth, elevation (rad), distance (m)
    target_jitter: tuple[float, float]  # where the camera looks, around the touched object (m)
    light: tuple[float, float, float]
    colour: tuple[float, float, float, float]  # per-channel gains and a brightness shift
    noise: float  # pixel noise std (0..1) of both streams
    seed: int  # pixel noise


class SimScene:
    """A pybullet client, a Taxim instance per calibration and the objects built so far."""

    def __init__(
        self,
        specs: list[assets.ObjectSpec],
        image_size: int,
        textures: list[tuple[int, int]] | None = None,
    ) -> None:
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)  # the camera's world: the scene's visual bodies
        # The sensor's world: one persistent collision body per object, moved into place. (Bodies
        # removed from a client can still answer its ray tests, so rays never see a removed one.)
        self.rays = p.connect(p.DIRECT)
        self.colliders: dict[int, int] = {}
        self.specs = specs
        self.size = image_size
        self.bodies: dict[int, int] = {}  # object -> body, for the objects of the current scene
        self.visuals: dict[int, dict[str, Any]] = {}  # object -> camera mesh arrays
        self.placed: list[int] = []
        self.meshes: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}
        self.textures: dict[tuple[int, int], Path] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="convitac-sim-")
        self.sensor = -1  # the housing's body in the camera's world (rebuilt per scene)
        self._taxim: dict[str, Any] = {}
        for obj, app in textures or []:  # texture files up front (cheap, in a fixed order)
            self._texture(obj, app)
        self._gel: dict[tuple[str, tuple[int, ...]], np.ndarray] = {}

    # ---- objects --------------------------------------------------------------------------
    def _mesh(self, obj: int, fine: bool = False) -> tuple[np.ndarray, np.ndarray]:
        key = (obj, fine)
        if key not in self.meshes:
            self.meshes[key] = assets.object_mesh(self.specs[obj], fine)
        return self.meshes[key]

    def _shapes(self, obj: int) -> int:
        """The object's collision body in the sensor's world, built once per process (its camera
        mesh is cached too; the camera's world is rebuilt per scene, see :meth:`place`)."""
        if obj not in self.colliders:
            p = self.p
            self._visual_arrays(obj)
            vf, ff = self._mesh(obj, fine=True)  # what the sensor's rays hit
            col = p.createCollisionShape(
                p.GEOM_MESH, vertices=vf.tolist(), indices=ff.flatten().tolist(),
                flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=self.rays,
            )  # fmt: skip
            self.colliders[obj] = p.createMultiBody(
                0, col, -1, basePosition=self._parked(obj), physicsClientId=self.rays
            )
        return self.colliders[obj]

    def _visual_arrays(self, obj: int) -> dict[str, Any]:
        """The camera mesh as pybullet wants it: vertices, indices, uvs, normals (lists)."""
        if obj not in self.visuals:
            import trimesh

            v, f = self._mesh(obj)
            normals = trimesh.Trimesh(v, f, process=False).vertex_normals
            self.visuals[obj] = {
                "vertices": v.tolist(),
                "indices": f.flatten().tolist(),
                "uvs": assets.spherical_uv(v).tolist(),
                "normals": np.asarray(normals).tolist(),
            }
        return self.visuals[obj]

    @staticmethod
    def _parked(obj: int) -> list[float]:
        return [10.0 + 0.5 * (obj % 40), 10.0 + 0.5 * (obj // 40), 0.0]

    def _texture(self, obj: int, appearance: int) -> Path:
        """The texture file of an object in an appearance (written once per process)."""
        key = (obj, appearance)
        if key not in self.textures:
            path = Path(self._tmp.name) / f"t{obj}_{appearance}.png"
            Image.fromarray(assets.texture(appearance, self.specs[obj])).save(path)
            self.textures[key] = path
        return self.textures[key]

    def _camera_world(self, spec: SceneSpec) -> None:
        """Rebuild the camera's world from nothing for this scene: the CPU renderer keeps drawing
        bodies that were removed, so only a reset world renders the same bytes every time."""
        p, cid = self.p, self.cid
        p.resetSimulation(physicsClientId=cid)
        ground = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.002], rgbaColor=[0.56, 0.55, 0.52, 1],
            physicsClientId=cid,
        )  # fmt: skip
        p.createMultiBody(0, -1, ground, basePosition=[0, 0, -0.002], physicsClientId=cid)
        housing = p.createVisualShape(  # a GelSight-sized housing, gel face at -z
            p.GEOM_BOX, halfExtents=[0.012, 0.0095, 0.016], rgbaColor=[0.18, 0.18, 0.2, 1],
            physicsClientId=cid,
        )  # fmt: skip
        self.sensor = p.createMultiBody(
            0, -1, housing, basePosition=[-5, -5, 0], physicsClientId=cid
        )
        self.bodies = {}
        for obj, app, (x, y), yaw in zip(
            spec.objects, spec.appearances, spec.positions, spec.yaws, strict=True
        ):
            vis = p.createVisualShape(p.GEOM_MESH, **self._visual_arrays(obj), physicsClientId=cid)
            v, _ = self._mesh(obj)
            q = p.getQuaternionFromEuler([0, 0, yaw])
            body = p.createMultiBody(
                0, -1, vis, basePosition=[x, y, -float(v[:, 2].min())], baseOrientation=q,
                physicsClientId=cid,
            )  # fmt: skip
            tex = p.loadTexture(str(self._texture(obj, app)), physicsClientId=cid)
            p.changeVisualShape(
                body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid
            )
            self.bodies[obj] = body

    def place(self, spec: SceneSpec) -> None:
        """Put the scene's objects on the table: the camera's world rebuilt for it, the collision
        bodies moved in the sensor's world (every other one parked far away)."""
        p = self.p
        self._camera_world(spec)
        for obj in self.placed:
            p.resetBasePositionAndOrientation(
                self.colliders[obj], self._parked(obj), [0, 0, 0, 1], physicsClientId=self.rays
            )
        self.placed = list(spec.objects)
        for obj, (x, y), yaw in zip(spec.objects, spec.positions, spec.yaws, strict=True):
            self._shapes(obj)
            v, _ = self._mesh(obj)
            q = p.getQuaternionFromEuler([0, 0, yaw])
            p.resetBasePositionAndOrientation(
                self.colliders[obj], [x, y, -float(v[:, 2].min())], q, physicsClientId=self.rays
            )
        p.performCollisionDetection(
            physicsClientId=self.rays
        )  # moved bodies: fresh bounds for rays

    # ---- contact ---------------------------------------------------------------------------
    def contact(self, spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
        """The point where the sensor meets the touched object and the surface normal there
        (world frame): a ray along ``approach`` through the aim point above the object."""
        p = self.p
        obj = spec.objects[0]
        size = self.specs[obj].size
        x, y = spec.positions[0]
        d = np.asarray(spec.approach)
        aim = np.array([x + spec.offset[0] * size, y + spec.offset[1] * size, size])
        target = self.colliders[obj]
        start, end = aim - 0.2 * d, aim + 0.2 * d
        hit = p.rayTest(start.tolist(), end.tolist(), physicsClientId=self.rays)[0]
        if hit[0] != target:  # missed (a thin edge): aim at the centre instead
            aim[:2] = (x, y)
            start, end = aim - 0.2 * d, aim + 0.2 * d
            hit = p.rayTest(start.tolist(), end.tolist(), physicsClientId=self.rays)[0]
        point = np.asarray(hit[3])
        normal = np.asarray(hit[4])
        if hit[0] != target or np.linalg.norm(normal) < 0.5:  # still missed: the top
            v, _ = self._mesh(obj)
            point = np.array([x, y, float(v[:, 2].max() - v[:, 2].min())])
            normal = np.array([0.0, 0.0, 1.0])
        normal = normal / np.linalg.norm(normal)
        if normal @ d > 0:
            normal = -normal
        return point, normal

    def gel_frame(self, normal: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
        """Two unit axes across the gel (its columns, its rows), perpendicular to ``normal``."""
        ref = np.array([0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(ref, normal)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        c, s = math.cos(roll), math.sin(roll)
        return c * e1 + s * e2, -s * e1 + c * e2

    def height_map(
        self, spec: SceneSpec, point: np.ndarray, normal: np.ndarray, shape: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(heights (H, W) mm, hit points in the object's frame (H*W, 3) mm)``: how far the
        surface lies beyond its closest point along the sensor axis; misses are 10 mm away."""
        p = self.p
        h, w = shape
        cols, rows = self.gel_frame(normal, spec.sensor_roll)
        u = (np.arange(w) + 0.5) / w * GEL_W_MM - GEL_W_MM / 2
        v = (np.arange(h) + 0.5) / h * GEL_H_MM - GEL_H_MM / 2
        U, V = np.meshgrid(u, v)
        origin = point + normal * RAY_START_M
        starts = origin + (U.reshape(-1, 1) * cols + V.reshape(-1, 1) * rows) / 1000
        ends = starts - normal * (2 * RAY_START_M)
        body = self.colliders[spec.objects[0]]
        hits = p.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=self.rays)
        dist = np.full(h * w, np.inf)
        pts = np.zeros((h * w, 3))
        for i, r in enumerate(hits):
            if r[0] == body:
                dist[i] = r[2] * 2 * RAY_START_M * 1000
                pts[i] = r[3]
        found = np.isfinite(dist)
        heights = np.full(h * w, 10.0)
        if found.any():
            heights[found] = dist[found] - dist[found].min()
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self.rays)
        inv_pos, inv_orn = p.invertTransform(pos, orn)
        rot = np.asarray(p.getMatrixFromQuaternion(inv_orn)).reshape(3, 3)
        local = (pts @ rot.T + np.asarray(inv_pos)) * 1000
        return heights.reshape(h, w), local

    # ---- camera ----------------------------------------------------------------------------
    def camera_frame(
        self, spec: SceneSpec, point: np.ndarray, normal: np.ndarray, gap_mm: float
    ) -> tuple[np.ndarray, tuple[int, int]]:
        """(S, S, 3) uint8 camera frame with the sensor ``gap_mm`` from the contact (negative:
        pressed in), and the contact point's pixel (x, y)."""
        img, _, px = self._camera(spec, point, normal, gap_mm)
        return img, px

    def segmentation(
        self, spec: SceneSpec, point: np.ndarray, normal: np.ndarray, gap_mm: float
    ) -> np.ndarray:
        """(S, S) body id per pixel of the same camera frame (for tests)."""
        return self._camera(spec, point, normal, gap_mm)[1]

    def _camera(
        self, spec: SceneSpec, point: np.ndarray, normal: np.ndarray, gap_mm: float
    ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        p = self.p
        cols, rows = self.gel_frame(normal, spec.sensor_roll)
        centre = point + normal * (gap_mm / 1000 + 0.016)  # housing centre; gel face at the gap
        m = np.stack([cols, rows, normal], 1)  # columns: the housing's x, y, z in the world
        q = _quaternion(m)
        p.resetBasePositionAndOrientation(self.sensor, centre.tolist(), q, physicsClientId=self.cid)
        az, el, dist = spec.camera
        x, y = spec.positions[0]
        target = np.array([x + spec.target_jitter[0], y + spec.target_jitter[1], 0.02])
        eye = target + dist * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), [0, 0, 1])
        proj = p.computeProjectionMatrixFOV(32, 1.0, 0.05, 2.0)
        s = self.size
        _, _, rgb, _, seg = p.getCameraImage(
            s, s, view, proj, renderer=p.ER_TINY_RENDERER, lightDirection=list(spec.light),
            shadow=0, physicsClientId=self.cid,
        )  # fmt: skip
        img = np.asarray(rgb, dtype=np.uint8).reshape(s, s, 4)[..., :3]
        seg = np.asarray(seg).reshape(s, s) & ((1 << 24) - 1)  # the body id (low 24 bits)
        return img, seg, _project(point, view, proj, s)

    # ---- optics ----------------------------------------------------------------------------
    def contact_mask(self, calibration: str, heights: np.ndarray, press_mm: float) -> np.ndarray:
        """Where the gel touches the object at ``press_mm``, by Taxim's own rule: the object
        (shifted so its closest point is ``press_mm`` beyond the gel's top) reaches past the domed
        gel surface by more than 0.4 of the press (its ``contact_scale``)."""
        import taxim

        key = (calibration, heights.shape)
        if key not in self._gel:
            folder = (
                taxim.CALIB_GELSIGHT if calibration == "gelsight" else taxim.CALIB_GELSIGHT_MINI
            )
            gel = np.load(folder / "gelmap.npy").astype(np.float32) * 0.0295  # mm
            img = Image.fromarray(gel - gel.max()).resize(
                heights.shape[::-1], Image.Resampling.BILINEAR
            )
            self._gel[key] = np.asarray(img, dtype=np.float64)
        gel = self._gel[key]
        shifted = heights - heights.min() - press_mm
        return ((np.minimum(shifted, gel) - gel) < -0.4 * press_mm) & (shifted < 0)

    def taxim(self, calibration: str) -> Any:
        if calibration not in self._taxim:
            import taxim

            folder = (
                taxim.CALIB_GELSIGHT if calibration == "gelsight" else taxim.CALIB_GELSIGHT_MINI
            )
            self._taxim[calibration] = taxim.Taxim(calib_folder=folder, backend="jax")
        return self._taxim[calibration]


def _quaternion(m: np.ndarray) -> list[float]:
    """(x, y, z, w) of a rotation matrix whose columns are the body axes in the world."""
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x = 0.25 * s, (m[2, 1] - m[1, 2]) / s
        y, z = (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x = (m[2, 1] - m[1, 2]) / s, 0.25 * s
        y, z = (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s
        y, z = 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s
        y, z = (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return [float(x), float(y), float(z), float(w)]


def _project(point: np.ndarray, view: Any, proj: Any, size: int) -> tuple[int, int]:
    """Pixel (x, y) of a world point through pybullet's column-major view and projection."""
    v = np.asarray(view).reshape(4, 4).T
    pr = np.asarray(proj).reshape(4, 4).T
    c = pr @ v @ np.append(point, 1.0)
    ndc = c[:3] / c[3]
    x = int(np.clip((ndc[0] + 1) / 2 * size, 0, size - 1))
    y = int(np.clip((1 - ndc[1]) / 2 * size, 0, size - 1))
    return x, y
