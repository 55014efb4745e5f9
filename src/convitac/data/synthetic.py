"""A procedural visual-tactile world in which the paper's mechanism matters.

What it models (DESIGN section 6):

* **Materials** have a *visual appearance* (colour and a printed pattern) and a *tactile
  micro-geometry* (a height field: a grating with a frequency and orientation, a bump lattice and
  smoothed noise), plus hardness and roughness. Materials are arranged in a chain so that material
  ``m`` shares its appearance with ``m ^ 1`` (a *look-alike*) and its micro-geometry with
  :func:`feel_alike` ``(m)`` (a *feel-alike*). Vision alone therefore caps material accuracy at
  50%, touch alone at 50%; only the pair identifies the material.
* **Scenes** hold the touched object and ``distractors`` other objects. A tactile sensor (a grey
  bar with a red tip) comes down from the top of the image and presses the touched object; only
  that object's material is the label. With probability ``confuser_prob`` one distractor is the
  touched material's feel-alike, so a model that does not find the contact region in the image
  cannot tell which appearance the touch belongs to.
* **Touch** is rendered GelSight-style: the object's surface (a sphere of object-specific radius
  carrying the micro-geometry) is pressed into the gel over ``touch_frames`` frames of growing
  depth; softer materials spread into a larger contact area; the height field is shaded by three
  coloured lights, marker dots move with the gel, and pixel noise is added.
* **Grasp success** depends on friction (roughness), softness, press depth and the object's mass
  (its size in the image), with ``label_noise`` of the labels flipped.

Every sample is a deterministic function of ``(seed, index)``: rendering happens in fixed chunks
with their own generators, so ``generate(n)`` returns a prefix of ``generate(m)`` for ``n <= m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from convitac.data.sample import ArrayDataset

CHUNK = 256  # samples per rendering chunk; part of the determinism contract

# Appearance palette: (name, RGB in 0..1). Look-alike materials share one entry.
_COLOURS = [
    ("ochre", (0.80, 0.60, 0.25)),
    ("teal", (0.20, 0.60, 0.60)),
    ("crimson", (0.75, 0.20, 0.25)),
    ("slate", (0.40, 0.45, 0.60)),
    ("olive", (0.50, 0.55, 0.20)),
    ("violet", (0.55, 0.35, 0.70)),
    ("sand", (0.85, 0.78, 0.55)),
    ("umber", (0.45, 0.30, 0.20)),
]
_FEELS = ["ridged", "pitted", "grooved", "pebbled", "combed", "dimpled", "ribbed", "knurled"]


def look_alike(m: int, num_materials: int) -> int:
    """The material that looks exactly like ``m`` but feels different."""
    return m ^ 1


def feel_alike(m: int, num_materials: int) -> int:
    """The material that feels exactly like ``m`` but looks different."""
    return (m + 1) % num_materials if m % 2 else (m - 1) % num_materials


@dataclass(frozen=True)
class MaterialTable:
    """Per-material properties, each a tensor indexed by material id."""

    appearance: torch.Tensor  # (K,) appearance class
    feel: torch.Tensor  # (K,) micro-geometry class
    hardness: torch.Tensor  # (K,) 1 = hard, 0 = soft
    roughness: torch.Tensor  # (K,) 1 = rough, 0 = smooth
    names: tuple[str, ...]


class SyntheticWorld:
    """Generator of visual-tactile samples. See the module docstring for what it models.

    Args:
        num_materials: even number of materials, at most 16.
        num_objects: distinct objects; object ``o`` is made of material ``o % num_materials``.
        image_size: side of the square vision and touch frames, in pixels.
        vision_frames: ``Nv``, camera frames of the approach and press.
        touch_frames: ``Nt``, tactile frames of the press.
        distractors: other objects in view.
        confuser_prob: probability that one distractor is the touched material's feel-alike.
        noise: pixel noise standard deviation on a 0..1 scale.
        label_noise: fraction of grasp labels flipped.
        seed: seeds everything.
    """

    def __init__(
        self,
        num_materials: int = 8,
        num_objects: int = 64,
        image_size: int = 64,
        vision_frames: int = 3,
        touch_frames: int = 3,
        distractors: int = 2,
        confuser_prob: float = 0.7,
        noise: float = 0.03,
        label_noise: float = 0.1,
        seed: int = 0,
    ) -> None:
        if num_materials < 4 or num_materials % 2 or num_materials > 2 * len(_COLOURS):
            raise ValueError(f"num_materials must be even and in [4, 16], got {num_materials}")
        if num_objects < num_materials:
            raise ValueError(
                f"num_objects ({num_objects}) must be >= num_materials ({num_materials})"
            )
        if not 0 <= distractors <= 3:
            raise ValueError(f"distractors must be in [0, 3], got {distractors}")
        if image_size < 16:
            raise ValueError(f"image_size must be >= 16, got {image_size}")
        if vision_frames < 1 or touch_frames < 1:
            raise ValueError("vision_frames and touch_frames must be >= 1")
        self.num_materials = num_materials
        self.num_objects = num_objects
        self.image_size = image_size
        self.vision_frames = vision_frames
        self.touch_frames = touch_frames
        self.distractors = distractors
        self.confuser_prob = confuser_prob
        self.noise = noise
        self.label_noise = label_noise
        self.seed = seed

        k = num_materials
        m = torch.arange(k)
        feel = ((m + 1) % k) // 2
        n_classes = k // 2
        g = torch.Generator().manual_seed(seed * 7919 + 1)
        # Hardness and roughness belong to the micro-geometry class, balanced over classes.
        rough_of_feel = torch.arange(n_classes) % 2
        hard_of_feel = (torch.arange(n_classes) // 2) % 2
        if n_classes % 4:  # odd class counts: fill hardness alternately from the other end
            hard_of_feel = torch.flip(torch.arange(n_classes) % 2, [0])
        names = tuple(f"{_COLOURS[m_ // 2][0]}-{_FEELS[int(feel[m_])]}" for m_ in range(k))
        self.materials = MaterialTable(
            appearance=m // 2,
            feel=feel,
            hardness=hard_of_feel[feel],
            roughness=rough_of_feel[feel],
            names=names,
        )
        # Appearance classes: colour, pattern frequency (cycles per image), orientation, contrast.
        self._colour = torch.tensor([c for _, c in _COLOURS[:n_classes]])  # (A, 3)
        self._pat_freq = torch.linspace(3.0, 7.0, n_classes)[torch.randperm(n_classes, generator=g)]
        self._pat_theta = torch.arange(n_classes) * (math.pi / n_classes)
        # Micro-geometry classes: grating frequency (cycles per sensor), orientation, amplitudes.
        self._grat_freq = torch.linspace(4.0, 9.0, n_classes)[
            torch.randperm(n_classes, generator=g)
        ]
        self._grat_theta = torch.arange(n_classes) * (math.pi / n_classes) + 0.3
        self._bump_amp = 0.15 + 0.55 * rough_of_feel.float()
        self._noise_amp = 0.05 + 0.35 * rough_of_feel.float()
        # Objects: material, radius (fraction of image), surface curvature, mass, friction.
        og = torch.Generator().manual_seed(seed * 7919 + 2)
        self.object_material = torch.arange(num_objects) % k
        self.object_radius = 0.13 + 0.07 * torch.rand(num_objects, generator=og)
        self.object_curv = 1.2 + 1.6 * torch.rand(num_objects, generator=og)
        self.object_shape = (
            torch.rand(num_objects, generator=og) < 0.5
        ).float()  # 0 disc, 1 square
        self.object_tint = 0.9 + 0.2 * torch.rand(num_objects, 3, generator=og)
        mass = (self.object_radius / 0.2) ** 2
        friction = 0.4 + 0.5 * self.materials.roughness[self.object_material].float()
        self._object_mass = mass
        self._object_friction = friction
        # Grasp threshold: median grip margin over a fixed reference draw of the press depth.
        ref = torch.Generator().manual_seed(12345)
        o = torch.randint(num_objects, (4096,), generator=ref)
        depth = 0.55 + 0.45 * torch.rand(4096, generator=ref)
        self._grasp_tau = float(self._grip_margin(o, depth).median())
        self._banks = self._make_banks()

    # ----------------------------------------------------------------------------------------
    def _grip_margin(self, obj: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        soft = 1.0 - self.materials.hardness[self.object_material[obj]].float()
        return self._object_friction[obj] * depth * (1 + 0.6 * soft) - 0.35 * self._object_mass[obj]

    def summary(self) -> str:
        """A human-readable description of the materials and what separates them."""
        k = self.num_materials
        rows = [
            f"Synthetic visual-tactile world: {k} materials, {self.num_objects} objects, "
            f"{self.image_size}px, Nv={self.vision_frames} Nt={self.touch_frames}, "
            f"{self.distractors} distractors, seed {self.seed}",
            f"{'id':>3} {'material':<18} {'hard':>4} {'rough':>5} {'looks like':>10} {'feels like':>10}",
        ]
        mt = self.materials
        for m in range(k):
            rows.append(
                f"{m:>3} {mt.names[m]:<18} {int(mt.hardness[m]):>4} {int(mt.roughness[m]):>5} "
                f"{look_alike(m, k):>10} {feel_alike(m, k):>10}"
            )
        rows.append("Vision alone or touch alone can reach at most 50% material accuracy.")
        return "\n".join(rows)

    def generate(self, num_samples: int, start: int = 0) -> ArrayDataset:
        """Render samples ``start .. start + num_samples - 1`` as an :class:`ArrayDataset`."""
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        s = self.image_size
        vision = np.empty((num_samples, self.vision_frames, 3, s, s), np.uint8)
        touch = np.empty((num_samples, self.touch_frames, 3, s, s), np.uint8)
        labels = {
            t: np.empty(num_samples, np.int64)
            for t in ("material", "hardness", "roughness", "grasp")
        }
        objects = np.empty(num_samples, np.int64)
        end = start + num_samples
        for c0 in range((start // CHUNK) * CHUNK, end, CHUNK):
            chunk = self._render_chunk(c0 // CHUNK)
            lo, hi = max(c0, start), min(c0 + CHUNK, end)
            src = slice(lo - c0, hi - c0)
            dst = slice(lo - start, hi - start)
            vision[dst] = chunk["vision"][src]
            touch[dst] = chunk["touch"][src]
            for t in labels:
                labels[t][dst] = chunk[t][src]
            objects[dst] = chunk["object"][src]
        meta: dict[str, list[Any]] = {
            "dataset": ["synthetic"] * num_samples,
            "object_id": [f"obj{o:03d}" for o in objects],
            "sequence_id": [f"seq{start + i:06d}" for i in range(num_samples)],
            "frame": [0] * num_samples,
        }
        return ArrayDataset(vision=vision, touch=touch, labels=labels, meta=meta)

    # ----------------------------------------------------------------------------------------
    def _render_chunk(self, chunk_index: int) -> dict[str, np.ndarray]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + chunk_index * 7 + 11)
        b, k, s = CHUNK, self.num_materials, self.image_size
        mt = self.materials
        # Which object is touched: objects are visited in shuffled rounds, so counts stay balanced.
        first = chunk_index * CHUNK
        obj = torch.empty(b, dtype=torch.long)
        for r in range(first // self.num_objects, (first + b - 1) // self.num_objects + 1):
            perm = torch.randperm(
                self.num_objects, generator=torch.Generator().manual_seed(self.seed * 31 + r)
            )
            for j in range(self.num_objects):
                i = r * self.num_objects + j - first
                if 0 <= i < b:
                    obj[i] = perm[j]
        mat = self.object_material[obj]  # (B,)

        # Scene layout: slot 0 is the touched object; slots are jittered quadrant centres.
        n_obj = 1 + self.distractors
        quad = torch.stack([torch.randperm(4, generator=g)[:n_obj] for _ in range(b)])  # (B, n_obj)
        cx = 0.27 + 0.46 * (quad % 2).float() + 0.05 * (torch.rand(b, n_obj, generator=g) - 0.5)
        cy = 0.30 + 0.44 * (quad // 2).float() + 0.05 * (torch.rand(b, n_obj, generator=g) - 0.5)
        other = torch.randint(self.num_objects, (b, max(self.distractors, 1)), generator=g)
        d_mat = self.object_material[other]
        # Distractors never share the touched material; one may be its feel-alike (the confuser).
        d_mat = torch.where(d_mat == mat[:, None], (d_mat + 2) % k, d_mat)
        if self.distractors:
            partner = torch.tensor([feel_alike(int(m), k) for m in range(k)])[mat]
            confuse = torch.rand(b, generator=g) < self.confuser_prob
            d_mat[:, 0] = torch.where(confuse, partner, d_mat[:, 0])
        scene_mat = torch.cat([mat[:, None], d_mat[:, : self.distractors]], 1)  # (B, n_obj)
        scene_obj = torch.cat([obj[:, None], other[:, : self.distractors]], 1)
        radius = self.object_radius[scene_obj]  # (B, n_obj)
        shape = self.object_shape[scene_obj]
        tint = self.object_tint[scene_obj]  # (B, n_obj, 3)

        lin = (torch.arange(s, dtype=torch.float32) + 0.5) / s
        yy, xx = lin.view(1, s, 1), lin.view(1, 1, s)  # image coordinates in [0, 1]

        # --- vision: background, then objects, then the sensor per frame -------------------
        bg_shade = 0.35 + 0.15 * torch.rand(b, 1, 1, 1, generator=g)
        img = bg_shade * (0.85 + 0.3 * yy.unsqueeze(0)).expand(b, 3, s, s).clone()  # (B, 3, H, W)
        phase = 2 * math.pi * torch.rand(b, n_obj, generator=g)
        for j in range(n_obj):
            app = mt.appearance[scene_mat[:, j]]
            rad = radius[:, j].view(b, 1, 1)
            # Disc (p=2) or rounded square (p=8): an L_p distance, computed on broadcast rows.
            p = (2.0 + 6.0 * shape[:, j]).view(b, 1, 1)
            dx = (xx - cx[:, j].view(b, 1, 1)).abs() / rad
            dy = (yy - cy[:, j].view(b, 1, 1)).abs() / rad
            rho = (dx**p + dy**p) ** (1 / p)  # (B, H, W): 1 at the object's edge
            mask = torch.sigmoid((1 - rho) * (rad * s / 1.5))
            th = self._pat_theta[app].view(b, 1, 1)
            f = 2 * math.pi * self._pat_freq[app].view(b, 1, 1)
            stripes = torch.sin(
                xx * (f * torch.cos(th)) + (yy * (f * torch.sin(th)) + phase[:, j].view(b, 1, 1))
            )
            shade = (1.0 - 0.3 * rho.clamp(max=1.0) ** 2) * mask  # a little 3-D look, masked
            tex = (0.72 + 0.28 * stripes) * shade  # (B, H, W)
            colour = (self._colour[app] * tint[:, j]).view(b, 3, 1, 1)
            img = torch.addcmul(
                img * (1 - mask).unsqueeze(1), colour, tex.unsqueeze(1)
            )  # (B, 3, H, W)

        # Contact point: near the touched object's centre.
        px = cx[:, 0] + 0.35 * radius[:, 0] * (torch.rand(b, generator=g) - 0.5)
        py = cy[:, 0] + 0.35 * radius[:, 0] * (torch.rand(b, generator=g) - 0.5)
        nv = self.vision_frames
        half_w = 0.05
        vis = torch.empty(b, nv, 3, s, s)
        red = torch.tensor([0.95, 0.1, 0.1]).view(1, 3, 1, 1).expand(b, 3, s, s)
        grey = torch.tensor(0.22).expand(b, 3, s, s)
        ax = torch.sigmoid((half_w - (xx - px.view(b, 1, 1)).abs()) * (s * 1.5))  # (B, 1, W)
        for t in range(nv):
            tip = (py - 0.12 * (nv - 1 - t) / max(nv - 1, 1)).view(b, 1, 1)  # sensor descends
            body = ax * torch.sigmoid((tip - yy) * (s * 1.5))  # (B, H, W)
            tip_d2 = (xx - px.view(b, 1, 1)) ** 2 + (yy - tip) ** 2
            tip_m = torch.sigmoid((half_w * 0.9 - tip_d2.sqrt()) * (s * 1.5))
            body = body * (1 - tip_m)
            frame = torch.lerp(img, grey, body.unsqueeze(1))  # (B, 3, H, W)
            vis[:, t] = frame.lerp_(red, tip_m.unsqueeze(1))

        # --- touch: GelSight-style rendering of the pressed height field --------------------
        nt = self.touch_frames
        u = (lin * 2 - 1).view(1, 1, s, 1)  # sensor coordinates in [-1, 1]
        v = (lin * 2 - 1).view(1, 1, 1, s)
        fc = mt.feel[mat]
        theta = (self._grat_theta[fc] + 0.15 * (torch.rand(b, generator=g) - 0.5)).view(b, 1, 1, 1)
        freq = self._grat_freq[fc].view(b, 1, 1, 1)
        ph = 2 * math.pi * torch.rand(b, 1, 1, 1, generator=g)
        grating = torch.sin(math.pi * freq * (u * torch.cos(theta) + v * torch.sin(theta)) + ph)
        bf = 1.5 * freq  # bump lattice; stays below Nyquist down to 32 px frames
        bumps = (torch.cos(math.pi * bf * u + ph) * torch.cos(math.pi * bf * v - ph)).clamp(
            min=0
        ) ** 2
        smooth = self._noise_bank(g, b, 1)  # (B, 1, H, W) smooth noise
        micro = (
            0.5 * grating
            + self._bump_amp[fc].view(b, 1, 1, 1) * bumps
            + self._noise_amp[fc].view(b, 1, 1, 1) * smooth
        )  # (B, 1, H, W) micro-geometry height, in units of the texture depth
        soft = 1.0 - mt.hardness[mat].float().view(b, 1, 1, 1)
        curv = self.object_curv[obj].view(b, 1, 1, 1) / (1.0 + 1.2 * soft)  # soft objects flatten
        depth = 0.55 + 0.45 * torch.rand(b, generator=g)  # press depth of the last frame
        frac = (torch.arange(nt, dtype=torch.float32) + 1) / nt
        d = (depth.view(b, 1) * frac.view(1, nt)).view(b, nt, 1, 1)  # (B, Nt, 1, 1)
        cu = 0.2 * (torch.rand(b, 1, 1, 1, generator=g) - 0.5)
        cv = 0.2 * (torch.rand(b, 1, 1, 1, generator=g) - 0.5)
        profile = curv * (u - cu) ** 2 + curv * (v - cv) ** 2  # (B, 1, H, W) sphere approximation
        pen = (d * 0.6) - profile  # (B, Nt, H, W) penetration of the surface into the gel
        contact = torch.sigmoid(pen * 40)
        height = torch.addcmul(pen.clamp_(min=0), contact, micro, value=0.06)
        # Shading: surface normal from central differences, three coloured lights (R, G, B).
        # Written as in-place passes over (B, Nt, H, W): generation is bound by memory traffic.
        hu = torch.zeros(b, nt, s, s)
        hv = torch.zeros(b, nt, s, s)
        torch.sub(height[..., 2:, :], height[..., :-2, :], out=hu[..., 1:-1, :])
        torch.sub(height[..., :, 2:], height[..., :, :-2], out=hv[..., :, 1:-1])
        hu.mul_(s / 4)
        hv.mul_(s / 4)
        nz = torch.mul(hu, hu).addcmul_(hv, hv).add_(1).rsqrt_()  # n_z of the unit normal
        hu.mul_(nz)  # n_u
        hv.mul_(nz)  # n_v
        # Lambertian response of each light relative to the flat gel (n = (0, 0, 1)):
        # I_c = base_c + g * (l_c . n - l_z) + 0.12 * contact, lights at azimuths 0, 120, 240 deg.
        gain, lxy, lz = 0.55, 0.8, 0.6
        shared = torch.mul(nz, gain * lz).add_(contact, alpha=0.12)  # terms common to R, G, B
        base = (0.45, 0.42, 0.50)
        tac = torch.empty(b, nt, 3, s, s)
        for c in range(3):
            az = 2 * math.pi * c / 3
            out = tac[:, :, c]
            torch.add(shared, hu, alpha=-gain * lxy * math.cos(az), out=out)
            out.add_(hv, alpha=-gain * lxy * math.sin(az)).add_(base[c] - gain * lz)
        # Marker dots on a lattice, displaced with the gel's local slope.
        spacing = 2.0 / 7
        mu = torch.add(u + spacing / 2, hu, alpha=-0.05).remainder_(spacing).sub_(spacing / 2)
        mv = torch.add(v + spacing / 2, hv, alpha=-0.05).remainder_(spacing).sub_(spacing / 2)
        dots = mu.mul_(mu).addcmul_(mv, mv).mul_(-1 / 0.03**2).exp_()  # (B, Nt, H, W)
        tac.mul_(dots.mul_(-0.75).add_(1).unsqueeze(2))

        # --- labels -----------------------------------------------------------------------
        margin = self._grip_margin(obj, depth)
        grasp = (margin > self._grasp_tau).long()
        flip = torch.rand(b, generator=g) < self.label_noise
        grasp = torch.where(flip, 1 - grasp, grasp)
        return {
            "vision": self._to_uint8(vis, g),
            "touch": self._to_uint8(tac, g),
            "material": mat.numpy(),
            "hardness": mt.hardness[mat].numpy(),
            "roughness": mt.roughness[mat].numpy(),
            "grasp": grasp.numpy(),
            "object": obj.numpy(),
            "contact": torch.stack([px, py], 1).numpy(),
            "scene_material": scene_mat.numpy(),
            "centres": torch.stack([cx, cy], 2).numpy(),
            "radius": radius.numpy(),
        }

    def _make_banks(self) -> dict[str, torch.Tensor]:
        """Fixed banks of noise fields, drawn once from the seed (indexing them beats randn)."""
        bg = torch.Generator().manual_seed(self.seed * 13 + 1)
        size = self.image_size
        white = torch.randn(256, 1, size, size, generator=bg)
        smooth = torch.nn.functional.avg_pool2d(
            torch.randn(256, 1, size, size, generator=bg), 5, 1, 2, count_include_pad=False
        )
        # "u8": pixel noise in 0..255 units with the +0.5 of rounding folded in.
        return {"smooth": smooth * 2, "u8": white * (self.noise * 255) + 0.5}

    def _noise_bank(self, g: torch.Generator, b: int, n: int) -> torch.Tensor:
        """(B, n, H, W) draws from a bank of smooth noise fields."""
        bank = self._banks["smooth"]
        pick = torch.randint(len(bank), (b * n,), generator=g)
        return bank[pick].view(b, n, self.image_size, self.image_size)

    def _to_uint8(self, x: torch.Tensor, g: torch.Generator) -> np.ndarray:
        """Add pixel noise and quantise (B, N, 3, H, W) floats in [0, 1] to uint8."""
        b, n = x.shape[:2]
        bank = self._banks["u8"]
        out = bank[torch.randint(len(bank), (b * n * 3,), generator=g)].view(x.shape)
        return out.add_(x, alpha=255).clamp_(0, 255).to(torch.uint8).numpy()

    def render_debug(self, chunk_index: int = 0) -> dict[str, np.ndarray]:
        """One raw chunk with scene geometry (contact point, object centres); for tests."""
        return self._render_chunk(chunk_index)
