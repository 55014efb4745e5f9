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

    def __init__(self, specs: list[assets.ObjectSpec], image_size: int) -> None:
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.specs = specs
        self.size = image_size
        self.bodies: dict[int, int] = {}  # object -> body, for the objects of the current scene
        self.shapes: dict[int, tuple[int, int]] = {}  # object -> (visual, collision) shape
        self.meshes: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}
        self.textures: dict[tuple[int, int], int] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="convitac-sim-")
        ground = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.002], rgbaColor=[0.56, 0.55, 0.52, 1],
            physicsClientId=self.cid,
        )  # fmt: skip
        p.createMultiBody(0, -1, ground, basePosition=[0, 0, -0.002], physicsClientId=self.cid)
        self.sensor = self._sensor_body()
        self._taxim: dict[str, Any] = {}
        self._bare: dict[tuple[str, tuple[int, int]], np.ndarray] = {}

    # ---- objects --------------------------------------------------------------------------
    def _mesh(self, obj: int, fine: bool = False) -> tuple[np.ndarray, np.ndarray]:
        key = (obj, fine)
        if key not in self.meshes:
            self.meshes[key] = assets.object_mesh(self.specs[obj], fine)
        return self.meshes[key]

    def _shapes(self, obj: int) -> tuple[int, int]:
        """The object's visual and collision shapes, built once per process."""
        if obj not in self.shapes:
            p = self.p
            v, f = self._mesh(obj)
            uv = assets.spherical_uv(v)
            import trimesh

            normals = trimesh.Trimesh(v, f, process=False).vertex_normals
            vis = p.createVisualShape(
                p.GEOM_MESH, vertices=v.tolist(), indices=f.flatten().tolist(),
                uvs=uv.tolist(), normals=np.asarray(normals).tolist(), physicsClientId=self.cid,
            )  # fmt: skip
            vf, ff = self._mesh(obj, fine=True)  # what the sensor's rays hit
            col = p.createCollisionShape(
                p.GEOM_MESH, vertices=vf.tolist(), indices=ff.flatten().tolist(),
                flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=self.cid,
            )  # fmt: skip
            self.shapes[obj] = (vis, col)
        return self.shapes[obj]

    def _texture(self, obj: int, appearance: int) -> int:
        key = (obj, appearance)
        if key not in self.textures:
            path = Path(self._tmp.name) / f"t{obj}_{appearance}.png"
            Image.fromarray(assets.texture(appearance, self.specs[obj])).save(path)
            self.textures[key] = self.p.loadTexture(str(path), physicsClientId=self.cid)
        return self.textures[key]

    def _sensor_body(self) -> int:
        p = self.p
        half = [0.012, 0.0095, 0.016]  # a GelSight-sized housing, gel face at -z
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=[0.18, 0.18, 0.2, 1], physicsClientId=self.cid
        )
        return p.createMultiBody(0, -1, vis, basePosition=[-5, -5, 0], physicsClientId=self.cid)

    def place(self, spec: SceneSpec) -> None:
        """Put the scene's objects on the table; the previous scene's bodies are removed (the
        CPU renderer draws every body, seen or not)."""
        p = self.p
        for body in self.bodies.values():
            p.removeBody(body, physicsClientId=self.cid)
        self.bodies = {}
        for obj, app, (x, y), yaw in zip(
            spec.objects, spec.appearances, spec.positions, spec.yaws, strict=True
        ):
            vis, col = self._shapes(obj)
            v, _ = self._mesh(obj)
            q = p.getQuaternionFromEuler([0, 0, yaw])
            body = p.createMultiBody(
                0, col, vis, basePosition=[x, y, -float(v[:, 2].min())], baseOrientation=q,
                physicsClientId=self.cid,
            )  # fmt: skip
            p.changeVisualShape(
                body, -1, textureUniqueId=self._texture(obj, app), rgbaColor=[1, 1, 1, 1],
                physicsClientId=self.cid,
            )  # fmt: skip
            self.bodies[obj] = body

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
        start, end = aim - 0.2 * d, aim + 0.2 * d
        hit = p.rayTest(start.tolist(), end.tolist(), physicsClientId=self.cid)[0]
        if hit[0] != self.bodies[obj]:  # missed (a thin edge): aim at the centre instead
            aim[:2] = (x, y)
            start, end = aim - 0.2 * d, aim + 0.2 * d
            hit = p.rayTest(start.tolist(), end.tolist(), physicsClientId=self.cid)[0]
        point = np.asarray(hit[3])
        normal = np.asarray(hit[4])
        if hit[0] != self.bodies[obj] or np.linalg.norm(normal) < 0.5:  # still missed: the top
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
        body = self.bodies[spec.objects[0]]
        hits = p.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=self.cid)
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
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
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
        _, _, rgb, _, _ = p.getCameraImage(
            s, s, view, proj, renderer=p.ER_TINY_RENDERER, lightDirection=list(spec.light),
            shadow=0, physicsClientId=self.cid,
        )  # fmt: skip
        img = np.asarray(rgb, dtype=np.uint8).reshape(s, s, 4)[..., :3]
        return img, _project(point, view, proj, s)

    # ---- optics ----------------------------------------------------------------------------
    def bare_gel(self, calibration: str, shape: tuple[int, int]) -> np.ndarray:
        """The sensor's image with nothing touching it (for the contact mask)."""
        key = (calibration, shape)
        if key not in self._bare:
            far = np.full(shape, 50.0)  # 50 mm beyond the gel: no contact anywhere
            self._bare[key] = np.asarray(self.taxim(calibration).render(far, with_shadow=False))
        return self._bare[key]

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
