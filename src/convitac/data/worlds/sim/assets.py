"""What the sim world's objects are made of: meshes, visual textures and tactile micro-geometry.

* **Meshes** (metres, centred, resting on z = 0 after placement): procedural superellipsoids,
  cylinders, blobs and bevelled boxes with random parameters, and, for a share of the objects,
  pybullet_data's ``random_urdfs`` meshes rescaled; every mesh is smoothed by Loop subdivision so
  no facet prints into the gel. Texture coordinates are spherical (most pybullet_data meshes have
  none).
* **Appearance** (what the camera sees): a procedural texture family (grain, weave, speckle,
  brushed, plain) in a colour range; each object jitters its colour and pattern scale.
* **Feel** (what the sensor feels): a micro-geometry family as a 3-D texture in the object's
  frame (ridges, weave, grit, smooth), so an object feels the same wherever it is touched, and a
  stiffness. ``roughness`` is the micro-geometry's RMS class, ``hardness`` the stiffness class,
  both as the materials' ``felt`` rule assigns them (:mod:`~convitac.data.worlds.materials`):
  every combination occurs, so neither label is a function of the other. Feels past the first
  four repeat a family with their own wavelength and direction, so every feel class differs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

APPEARANCE_FAMILIES = ("grain", "weave", "speckle", "brushed", "plain")
APPEARANCE_COLOURS = [  # base RGB in 0..1 per appearance class
    (0.80, 0.58, 0.26),
    (0.20, 0.58, 0.60),
    (0.74, 0.22, 0.25),
    (0.42, 0.46, 0.62),
    (0.52, 0.56, 0.22),
    (0.56, 0.36, 0.70),
    (0.86, 0.78, 0.56),
    (0.46, 0.31, 0.20),
]
MICRO_RMS_MM = {"ridges": 0.055, "weave": 0.018, "grit": 0.05, "smooth": 0.004}
ROUGH_FAMILIES = ("ridges", "grit")
SHAPES = ("superellipsoid", "cylinder", "blob", "box", "urdf")


@dataclass(frozen=True)
class ObjectSpec:
    """One physical object: its shape parameters and its own visual and tactile jitter."""

    index: int
    shape: str
    size: float  # metres, the largest half extent
    params: tuple[float, ...]  # shape parameters
    colour_jitter: tuple[float, float, float]
    pattern_scale: float  # multiplies the texture's spatial frequency
    micro_scale: float  # multiplies the micro-geometry's wavelength
    seed: int


def draw_objects(num: int, seed: int, urdf_share: float) -> list[ObjectSpec]:
    """Object specs, deterministic in ``seed`` (independent of the material each is made of)."""
    rng = np.random.default_rng(seed * 7919 + 101)
    out = []
    for i in range(num):
        shape = "urdf" if rng.random() < urdf_share else SHAPES[int(rng.integers(4))]
        size = float(rng.uniform(0.028, 0.045))
        if shape == "superellipsoid":
            params: tuple[float, ...] = (
                float(rng.uniform(0.4, 1.6)),  # e1 (vertical squareness)
                float(rng.uniform(0.4, 1.6)),  # e2
                float(rng.uniform(0.6, 1.0)),  # y/x
                float(rng.uniform(0.5, 0.9)),  # z/x
            )
        elif shape == "cylinder":
            params = (float(rng.uniform(0.6, 1.0)), float(rng.uniform(0.6, 1.4)))  # r/x, h/x
        elif shape == "blob":
            params = tuple(float(x) for x in rng.normal(0, 0.12, 6))  # low-order bumps
        elif shape == "box":
            params = tuple(float(x) for x in rng.uniform(0.6, 1.0, 3)) + (
                float(rng.uniform(0.15, 0.35)),  # bevel, share of the smallest half extent
            )
        else:
            params = (float(rng.integers(1000)),)  # which random_urdfs mesh
        out.append(
            ObjectSpec(
                index=i,
                shape=shape,
                size=size,
                params=params,
                colour_jitter=tuple(float(x) for x in rng.normal(0, 0.06, 3)),  # type: ignore[arg-type]
                pattern_scale=float(math.exp(rng.normal(0, 0.15))),
                micro_scale=float(math.exp(rng.normal(0, 0.1))),
                seed=int(rng.integers(2**31)),
            )
        )
    return out


# ---- meshes -------------------------------------------------------------------------------------
def object_mesh(spec: ObjectSpec, fine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) metres, faces (F, 3))`` of an object, smoothed, centred on its bounding
    box's centre, scaled so its largest half extent is ``spec.size``. ``fine``: the mesh the
    sensor's rays hit (about 20k faces, so no facet prints into the gel); else the camera's
    (about a quarter of that: the CPU renderer's cost grows with the faces)."""
    import trimesh

    mesh: Any
    if spec.shape == "superellipsoid":
        e1, e2, sy, sz = spec.params[:4]
        mesh = _superellipsoid(e1, e2, sy, sz)
    elif spec.shape == "cylinder":
        r, h = spec.params
        mesh = trimesh.creation.cylinder(radius=r, height=h, sections=24)
        mesh = _bevel(mesh, 0.25 * min(r, h / 2))
    elif spec.shape == "blob":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        v = mesh.vertices
        c = spec.params
        bump = 1 + c[0] * v[:, 0] * v[:, 1] + c[1] * v[:, 1] * v[:, 2] + c[2] * v[:, 2] * v[:, 0]
        bump += c[3] * (v[:, 0] ** 2 - v[:, 1] ** 2) + c[4] * v[:, 2] ** 2 + c[5] * v[:, 0]
        mesh = trimesh.Trimesh(v * bump[:, None], mesh.faces, process=False)
    elif spec.shape == "box":
        ext = np.array(spec.params[:3])
        mesh = trimesh.creation.box(extents=2 * ext)
        mesh = _bevel(mesh, spec.params[3] * float(ext.min()))
    else:
        mesh = _urdf_mesh(int(spec.params[0]))
    mesh = _smooth(_coarse(mesh), 2 if fine else 1)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    v = v - (v.max(0) + v.min(0)) / 2
    v = v * (spec.size / np.abs(v).max())
    return v, np.asarray(mesh.faces, dtype=np.int64)


def _coarse(mesh: object, faces: int = 1200) -> object:
    """At most about ``faces`` faces before subdivision (quadric decimation where available)."""
    n = len(mesh.faces)  # type: ignore[attr-defined]
    if n <= faces:
        return mesh
    try:
        return mesh.simplify_quadric_decimation(face_count=faces)  # type: ignore[attr-defined]
    except (ImportError, ModuleNotFoundError, ValueError):  # no fast_simplification: keep it
        return mesh


def _smooth(mesh: object, iterations: int) -> object:
    """Loop subdivision; a mesh that is not a clean 2-manifold is repaired first, and if it
    still is not, subdivided at midpoints and Laplacian-smoothed."""
    import trimesh

    for attempt in range(2):
        try:
            return mesh.subdivide_loop(iterations=iterations)  # type: ignore[attr-defined]
        except (ValueError, AssertionError, IndexError):  # not a clean 2-manifold
            if attempt:
                break
            mesh.update_faces(mesh.nondegenerate_faces())  # type: ignore[attr-defined]
            mesh.update_faces(mesh.unique_faces())  # type: ignore[attr-defined]
            mesh.merge_vertices()  # type: ignore[attr-defined]
    out = mesh
    for _ in range(iterations):
        out = out.subdivide()  # type: ignore[attr-defined]
    trimesh.smoothing.filter_laplacian(out, iterations=3)
    return out


def _superellipsoid(e1: float, e2: float, sy: float, sz: float, n: int = 16) -> Any:
    """A superellipsoid surface (signed-power parametrisation) as a closed mesh."""
    import trimesh

    def f(w: np.ndarray, m: float) -> np.ndarray:
        return np.sign(w) * np.abs(w) ** m

    eta = np.linspace(-math.pi / 2, math.pi / 2, n)
    omega = np.linspace(-math.pi, math.pi, 2 * n, endpoint=False)
    E, W = np.meshgrid(eta, omega, indexing="ij")
    x = f(np.cos(E), e1) * f(np.cos(W), e2)
    y = sy * f(np.cos(E), e1) * f(np.sin(W), e2)
    z = sz * f(np.sin(E), e1)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    faces = []
    cols = 2 * n
    for i in range(n - 1):
        for j in range(cols):
            a, b = i * cols + j, i * cols + (j + 1) % cols
            c, d = (i + 1) * cols + j, (i + 1) * cols + (j + 1) % cols
            faces += [[a, b, d], [a, d, c]]
    mesh = trimesh.Trimesh(v, np.array(faces), process=True)  # merges the pole rings
    mesh.remove_unreferenced_vertices()
    return mesh


def _bevel(mesh: object, radius: float) -> object:
    """Round a convex mesh's edges: the Minkowski-like blend of the mesh with a sphere, as the
    convex hull of its vertices pushed out along sphere directions, scaled back."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=radius).vertices
    inner = mesh.vertices * (1 - radius / np.abs(mesh.vertices).max(0).min())  # type: ignore[attr-defined]
    pts = (inner[:, None, :] + sphere[None]).reshape(-1, 3)
    return trimesh.convex.convex_hull(pts)


def _urdf_mesh(which: int) -> object:
    """One of pybullet_data's ``random_urdfs`` meshes (000-999), as shipped with pybullet."""
    from pathlib import Path

    import pybullet_data
    import trimesh

    root = Path(pybullet_data.getDataPath()) / "random_urdfs"
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    folder = folders[which % len(folders)]
    obj = next(iter(sorted(folder.glob("*.obj"))))
    mesh = trimesh.load(str(obj), force="mesh", process=True)
    return mesh


def spherical_uv(v: np.ndarray) -> np.ndarray:
    """(V, 2) texture coordinates from the direction of each vertex from the centre."""
    r = np.linalg.norm(v, axis=1).clip(min=1e-9)
    u = np.arctan2(v[:, 1], v[:, 0]) / (2 * math.pi) + 0.5
    w = np.arccos(np.clip(v[:, 2] / r, -1, 1)) / math.pi
    return np.stack([u, w], 1)


# ---- appearance -----------------------------------------------------------------------------------
def texture(appearance: int, spec: ObjectSpec, size: int = 128) -> np.ndarray:
    """(size, size, 3) uint8 texture of appearance class ``appearance`` for object ``spec``."""
    rng = np.random.default_rng(spec.seed)
    family = APPEARANCE_FAMILIES[appearance % len(APPEARANCE_FAMILIES)]
    base = np.clip(np.array(APPEARANCE_COLOURS[appearance % len(APPEARANCE_COLOURS)])
                   + np.array(spec.colour_jitter), 0, 1)  # fmt: skip
    yy, xx = np.mgrid[0:size, 0:size] / size
    k = spec.pattern_scale
    if family == "grain":
        field = np.sin(2 * math.pi * (6 * k) * (yy + 0.08 * np.sin(2 * math.pi * 3 * xx)))
        field = 0.6 * field + 0.4 * _smooth_noise(rng, size, 6)
    elif family == "weave":
        field = np.sign(np.sin(2 * math.pi * 8 * k * xx)) * np.sign(
            np.sin(2 * math.pi * 8 * k * yy)
        )
    elif family == "speckle":
        field = (rng.random((size, size)) > 0.9).astype(np.float64) * 2 - 1
    elif family == "brushed":
        field = _smooth_noise(rng, size, 1, stretch=16)
    else:  # plain
        field = 0.2 * _smooth_noise(rng, size, 3)
    shade = 0.78 + 0.22 * np.clip(field, -1, 1)
    return (np.clip(base[None, None] * shade[..., None], 0, 1) * 255).astype(np.uint8)


def _smooth_noise(rng: np.random.Generator, size: int, cells: int, stretch: int = 1) -> np.ndarray:
    """Value noise in [-1, 1] with about ``cells`` features per side (x stretched by ``stretch``)."""
    from PIL import Image

    coarse = rng.random((cells * stretch + 1, cells + 1)).astype(np.float32)
    img = Image.fromarray(coarse).resize((size, size), Image.Resampling.BICUBIC)
    a = np.asarray(img, dtype=np.float64)
    return 2 * (a - a.min()) / max(a.max() - a.min(), 1e-9) - 1


# ---- feel -----------------------------------------------------------------------------------------
def feel_family(feel: int) -> tuple[str, int]:
    """``(micro-geometry family, stiffness class 1 = hard)`` of feel class ``feel``: rough feels
    are ridges or grit, smooth ones weave or smooth; stiffness is the ``felt`` hardness."""
    from convitac.data.worlds.materials import rendered_properties

    hard, rough = (int(x[feel]) for x in rendered_properties(feel + 1))
    family = (ROUGH_FAMILIES if rough else ("weave", "smooth"))[(feel // 2) % 2]
    return family, hard


def micro_geometry(feel: int, spec: ObjectSpec, points_mm: np.ndarray) -> np.ndarray:
    """Height (mm, towards the sensor) of the feel's 3-D texture at ``points_mm`` (N, 3), points
    in the object's frame: an object feels the same wherever it is touched."""
    family, _ = feel_family(feel)
    amp = MICRO_RMS_MM[family] * math.sqrt(2)
    variant = feel // 4  # feels past the first four: their own wavelength and direction
    p = points_mm / (spec.micro_scale * (1 + 0.3 * variant))
    if family == "ridges":
        a = 0.6435 + 0.7 * variant
        return amp * np.sin(2 * math.pi * (p @ np.array([math.cos(a), math.sin(a), 0.0])) / 1.1)
    if family == "weave":
        return amp * np.sin(2 * math.pi * p[:, 0] / 1.6) * np.sin(2 * math.pi * p[:, 1] / 1.6) * 2
    if family == "grit":
        rng = np.random.default_rng(991)  # one grit pattern per family: a property of the feel
        dirs = rng.normal(size=(10, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        waves = rng.uniform(0.45, 0.8, 10)
        phases = rng.uniform(0, 2 * math.pi, 10)
        out = np.zeros(len(p))
        for d, w, ph in zip(dirs, waves, phases, strict=True):
            out += np.sin(2 * math.pi * (p @ d) / w + ph)
        return amp * out / math.sqrt(5)
    return amp * np.sin(2 * math.pi * p[:, 0] / 7.0)  # smooth: a faint long wave
