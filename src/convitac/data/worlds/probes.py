"""Procedural world v3: several identical probes in view, the touch from one of them.

What v2 lacked (the evidence issue): a task that needs *cross-modal correspondence*. In v2 a red
tip marked the one contact, so vision located it alone and the material was additively
separable (appearance at the tip + feel). Here:

* **Probes.** In a share ``1 - single_probe_prob`` of the scenes, ``probes`` identical probes
  press different objects; the tactile stream comes from one of them (the *active* probe, on the
  touched object), drawn uniformly. Which probe is active is identifiable only by relating the
  two streams, by either of two cues: *where* each probe presses its object (at its centre, or
  near its left or right edge, a different place per probe: the camera sees it, and the gel sees
  the contact cut off by the object's edge on that side, in every contact frame), and *when*
  (each probe makes contact at its own frame: the tactile frames show no contact before the
  active probe's onset and a growing contact after it). In the other scenes one probe presses the
  touched object (as in v2, vision locates the contact alone).
* **Confusers.** The first other object is, with ``confuser_prob``, of the touched block's other
  appearance (random feel), and carries the decoy probe in multi-probe scenes: vision then sees
  both appearances the touch allows, each under a probe. Other objects are uniform.
* **Labels.** Materials in blocks of four (:mod:`~convitac.data.worlds.materials`, ``paired``
  rule): material needs appearance and feel; hardness and roughness are assigned so that each
  needs both modalities too (the gel is rendered with the feel's stiffness and micro-roughness,
  so no pixel gives a single modality the label). Grasp success depends on the felt stiffness and
  micro-roughness, the press depth and the object's size, with ``label_noise`` flipped.
* **Variability within a class**: every object has its own stripe and grating frequency,
  spread past the neighbouring classes' (no single attribute names a class), and its own tint and
  stripe orientation (scaled by ``jitter``); the sensor is rotated a little per touch; presses are
  shallower than in v2; pixel noise as before.
* **Limits.** A single modality is capped: touch knows the feel (block, one bit), never the
  appearance; vision knows the appearance under each probe but not which probe is active.
  :meth:`ProbeWorld.limits` computes every task's caps from the scene sampler itself.
* **Pixels.** Scenes are sampled first (:meth:`ProbeWorld.sample_scenes`), then the camera and
  the tactile sensor are rendered from them with their own random streams. The camera reads only
  appearances, shapes and probes; the tactile renderer only the touched object's feel, shape and
  press. Swapping every feel leaves the camera frames bit-identical, swapping appearances leaves
  the tactile frames bit-identical (a test renders both).

``meta`` carries ``contact_px`` (the active probe's tip, per camera frame), ``probe_px`` (every
probe's tip in the last frame, the active first), ``onset`` (the active probe's onset frame) and
``contact_mask`` (the last tactile frame's contact region).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from convitac.data.worlds.limits import binned, combine, cross_fitted
from convitac.data.worlds.materials import material_table, rendered_properties
from convitac.data.worlds.procedural import SyntheticWorld
from convitac.errors import UserError

# Where a probe presses its object, as a share of the object's radius from its centre (x only):
# the centre, towards the left edge, towards the right edge. The gel is as wide as the object's
# radius on each side, so pressing 0.65 radii left of centre it sees the object end 0.35 of its
# half-width left of its centre line (EDGE_U), and mirrored on the right.
PLACES = ("centre", "left", "right")
PLACE_X = torch.tensor([0.0, -0.65, 0.65])
EDGE_U = 0.35


@dataclass(frozen=True)
class Scenes:
    """A chunk of sampled scenes, everything rendering and labels need (B scenes, S slots).

    Slot 0 is the touched object (the active probe's). Camera-side fields are per slot; the
    tactile fields describe the touched object and the active press only.
    """

    obj: torch.Tensor  # (B,) touched object
    material: torch.Tensor  # (B,) touched material
    slot_object: torch.Tensor  # (B, S)
    appearance: torch.Tensor  # (B, S) appearance class per slot
    centre: torch.Tensor  # (B, S, 2) x, y in [0, 1]
    probed: torch.Tensor  # (B, S) bool: a probe presses this slot
    onset: torch.Tensor  # (B, S) frame the probe makes contact (-1: no probe)
    place: torch.Tensor  # (B, S) where on its object a probe presses: 0 centre, 1 left, 2 right
    press: torch.Tensor  # (B, S) press depth of each probe (0..1)
    contact: torch.Tensor  # (B, S, 2) contact point per slot, x, y in [0, 1]
    feel: torch.Tensor  # (B,) feel class of the touched object
    rotation: torch.Tensor  # (B,) sensor rotation, radians
    offset: torch.Tensor  # (B, 2) contact centre on the gel, in [-1, 1] units
    grasp: torch.Tensor  # (B,) grasp label (noise included)


class ProbeWorld(SyntheticWorld):
    """World v3 (see the module docstring). Arguments as :class:`SyntheticWorld`, plus:

    Args:
        probes: probes pressing objects in multi-probe scenes (2 or 3; at most
            ``1 + distractors`` and at most the frame count, so onsets are distinct).
        single_probe_prob: share of scenes with one probe only (vision then locates the contact);
            the difficulty knob, set on val (README).
        jitter: scale of the within-class variability of orientation, tint and sensor rotation
            (the frequencies always overlap neighbouring classes').
    """

    version = 3

    def __init__(
        self,
        *args: Any,
        probes: int = 2,
        single_probe_prob: float = 0.7,
        jitter: float = 0.25,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if not 1 <= probes <= 3:
            raise UserError(f"synthetic.probes must be 1, 2 or 3, got {probes}")
        if probes > 1 + self.distractors:
            raise UserError(
                f"synthetic.probes {probes} needs at least {probes - 1} other objects in view "
                f"(synthetic.distractors is {self.distractors})"
            )
        if not 0 <= single_probe_prob <= 1:
            raise UserError(f"single_probe_prob must be in [0, 1], got {single_probe_prob}")
        if not 0 <= jitter <= 3:
            raise UserError(f"synthetic.jitter must be in [0, 3], got {jitter}")
        self.probes, self.single_probe_prob, self.jitter = probes, single_probe_prob, jitter
        # Contact onsets live on one time axis for both streams: slot k starts at time (k+1)/n,
        # camera frame t is at time (t+1)/Nv and tactile frame t at (t+1)/Nt.
        self.onset_slots = min(self.vision_frames, self.touch_frames)
        self.materials = material_table(self.num_materials, "paired")
        self._hard_of_feel, self._rough_of_feel = rendered_properties(self.factors.num_feels)
        self._bump_amp = 0.15 + 0.55 * self._rough_of_feel.float()
        self._noise_amp = 0.05 + 0.35 * self._rough_of_feel.float()
        # Per-object variability: the stripe and grating frequencies, the stripe orientation and
        # the tint (the last two scaled by ``jitter``).
        og = torch.Generator().manual_seed(self.seed * 7919 + 3)
        n = self.num_objects
        # The frequencies always spread past the neighbouring classes' (about one class spacing):
        # no single attribute names a class; colour and orientation still do together.
        self.object_pat_scale = torch.exp(0.25 * torch.randn(n, generator=og))
        self.object_pat_dtheta = 0.25 * jitter * torch.randn(n, generator=og)
        self.object_grat_scale = torch.exp(0.2 * torch.randn(n, generator=og))
        self.object_tint = (1 + 0.12 * jitter * torch.randn(n, 3, generator=og)).clamp(0.6, 1.4)
        self.object_tint = self.object_tint * (0.9 + 0.2 * torch.rand(n, 1, generator=og))
        ref = torch.Generator().manual_seed(12345)
        o = torch.randint(n, (4096,), generator=ref)
        f = self.object_feel[o]
        depth = 0.35 + 0.65 * torch.rand(4096, generator=ref)
        self._grasp_tau = float(self._grip_margin_v3(o, f, depth).median())

    # ---- scenes -------------------------------------------------------------------------------
    def _grip_margin_v3(
        self, obj: torch.Tensor, feel: torch.Tensor, depth: torch.Tensor
    ) -> torch.Tensor:
        """Grip margin: felt friction x press depth x (1 + softness) - weight (the object's size)."""
        soft = 1.0 - self._hard_of_feel[feel].float()
        friction = 0.4 + 0.5 * self._rough_of_feel[feel].float()
        return friction * depth * (1 + 0.6 * soft) - 0.35 * self._object_mass[obj]

    def sample_scenes(self, g: torch.Generator, obj: torch.Tensor) -> Scenes:
        """Scenes for touched objects ``obj`` (B,): composition, layout, probes, presses, labels.

        The one place a scene is drawn, shared by rendering and :meth:`limits`.
        """
        b, n = len(obj), self.onset_slots
        mat = self.object_material[obj]
        d_mat = self.sample_scene_materials(g, mat)  # (B, d); slot 1 may be the confuser
        split = self.object_split[obj][:, None].expand_as(d_mat)
        size = self._pool_size[split, d_mat]
        other = self._pool[split, d_mat, (torch.rand(d_mat.shape, generator=g) * size).long()]
        slot_obj = torch.cat([obj[:, None], other], 1)  # (B, S)
        slots = slot_obj.shape[1]
        quad = torch.stack([torch.randperm(4, generator=g)[:slots] for _ in range(b)])
        cx = 0.27 + 0.46 * (quad % 2).float() + 0.05 * (torch.rand(b, slots, generator=g) - 0.5)
        cy = 0.34 + 0.40 * (quad // 2).float() + 0.05 * (torch.rand(b, slots, generator=g) - 0.5)
        multi = torch.rand(b, generator=g) >= self.single_probe_prob
        probed = torch.zeros(b, slots, dtype=torch.bool)
        probed[:, 0] = True
        if self.probes > 1:
            probed[:, 1 : self.probes] = multi[:, None]
        # Onsets on a common time axis of n slots (n = the smaller frame count): distinct per
        # scene where there are enough slots (else they may coincide: the place still differs).
        order = torch.argsort(torch.rand(b, max(n, slots), generator=g), 1) % n
        onset = order[:, :slots].clone()
        onset = torch.where(probed, onset, torch.full_like(onset, -1))
        press = 0.35 + 0.65 * torch.rand(b, slots, generator=g)
        radius = self.object_radius[slot_obj]
        place = torch.argsort(torch.rand(b, len(PLACES), generator=g), 1)  # distinct per scene
        place = torch.cat([place, place[:, :1].expand(b, max(0, slots - len(PLACES)))], 1)
        place = place[:, :slots]
        jit = 0.3 * radius * (torch.rand(b, slots, generator=g) - 0.5)
        contact = torch.stack([cx + PLACE_X[place] * radius, cy + jit], 2)
        feel = self.object_feel[obj]
        rotation = 0.26 * self.jitter * (torch.rand(b, generator=g) - 0.5)  # about +/- 7 deg
        offset = 0.2 * (torch.rand(b, 2, generator=g) - 0.5)
        margin = self._grip_margin_v3(obj, feel, press[:, 0])
        grasp = (margin > self._grasp_tau).long()
        flip = torch.rand(b, generator=g) < self.label_noise
        grasp = torch.where(flip, 1 - grasp, grasp)
        return Scenes(
            obj=obj,
            material=mat,
            slot_object=slot_obj,
            appearance=self.object_appearance[slot_obj],
            centre=torch.stack([cx, cy], 2),
            probed=probed,
            onset=onset,
            place=place,
            press=press,
            contact=contact,
            feel=feel,
            rotation=rotation,
            offset=offset,
            grasp=grasp,
        )

    @staticmethod
    def swap_feel(scenes: Scenes) -> Scenes:
        """Every object's feel replaced by its block partner's (``j`` flipped): the camera sees
        the same scene, the sensor feels another material."""
        return replace(scenes, feel=scenes.feel ^ 1, material=scenes.material ^ 1)

    @staticmethod
    def swap_appearance(scenes: Scenes) -> Scenes:
        """Every object's appearance replaced by its block partner's (``i`` flipped): the sensor
        feels the same press, the camera sees other colours and patterns."""
        return replace(scenes, appearance=scenes.appearance ^ 1, material=scenes.material ^ 2)

    # ---- limits -------------------------------------------------------------------------------
    def limits(self, num_scenes: int = 1_000_000, seed: int = 0) -> dict[str, dict[str, float]]:
        """Best achievable accuracy of every task from vision only, touch only and both.

        Monte-Carlo over :meth:`sample_scenes` (objects drawn uniformly, their own split's pools).
        What each modality observes (object attributes such as tint, size and frequencies are
        drawn independently of the material, so they carry no label information on new objects):

        * vision: for every probed slot its appearance class, where and when it presses, its press
          depth and size; the appearances of the other objects. It cannot see which probe is
          active (the place and the onset are drawn independently of everything else).
        * touch: the touched object's feel class, and where, when and how deep the active probe
          presses.
        * both: all of it, hence which probe is active.

        Grasp depends on continuous quantities (press depth, size): they are binned into 8
        levels, so its row is the accuracy of the best binned rule, a lower bound of the optimum
        that approaches it as bins refine; ``1 - label_noise`` caps every column.
        """
        g = torch.Generator().manual_seed(seed)
        obj = torch.randint(self.num_objects, (num_scenes,), generator=g)
        sc = self.sample_scenes(g, obj)
        depth_bin = binned(sc.press, 8, 0.35, 1.0)
        size_bin = binned(self.object_radius[sc.slot_object], 8, 0.13, 0.20)
        material_keys = self._material_keys_of(sc)
        pressed = torch.where(sc.probed, 1 + depth_bin * 8 + size_bin, torch.zeros_like(depth_bin))
        vision_grasp = combine(*pressed.sort(1).values.unbind(1))  # appearance says nothing of it
        touch_grasp = combine(sc.feel, depth_bin[:, 0], sc.place[:, 0])
        both_grasp = combine(sc.feel, depth_bin[:, 0], size_bin[:, 0])
        mt = self.materials
        out: dict[str, dict[str, float]] = {}
        for task, y in (
            ("material", sc.material),
            ("hardness", mt.hardness[sc.material]),
            ("roughness", mt.roughness[sc.material]),
        ):
            out[task] = cross_fitted(material_keys, y)
        out["grasp"] = cross_fitted(
            {"vision": vision_grasp, "touch": touch_grasp, "both": both_grasp}, sc.grasp
        )
        return out

    @staticmethod
    def _material_keys_of(sc: Scenes) -> dict[str, torch.Tensor]:
        """What each modality observes of the material in scenes ``sc``: vision the appearance
        under every probe and of every other object (one code per slot, sorted, so the slot
        order, which carries the answer, is lost), touch the feel class, both the material."""
        free = torch.where(sc.probed, torch.zeros_like(sc.appearance), 1 + sc.appearance)
        under = torch.where(sc.probed, 1 + sc.appearance, torch.zeros_like(sc.appearance))
        vision = combine(*under.sort(1).values.unbind(1), *free.sort(1).values.unbind(1))
        return {"vision": vision, "touch": sc.feel, "both": sc.material}

    def material_keys(
        self, num_scenes: int = 1_000_000, seed: int = 0
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        obj = torch.randint(self.num_objects, (num_scenes,), generator=g)
        sc = self.sample_scenes(g, obj)
        return self._material_keys_of(sc), sc.material

    # ---- rendering ----------------------------------------------------------------------------
    def _render_chunk(self, chunk_index: int) -> dict[str, Any]:
        base = self.seed * 1_000_003 + chunk_index * 7
        g = torch.Generator().manual_seed(base + 13)  # the scene
        scenes = self.sample_scenes(g, self._touched_objects(chunk_index))
        return self.render(scenes, base)

    def render(self, sc: Scenes, base: int) -> dict[str, Any]:
        """Camera and tactile frames of ``sc``, each from its own random stream (``base``)."""
        gv = torch.Generator().manual_seed(base + 17)
        gt = torch.Generator().manual_seed(base + 19)
        vision, tips = self._render_vision(sc, gv)
        touch, mask = self._render_touch(sc, gt)
        mt = self.materials
        probe_px = (sc.contact * self.image_size).long().clamp_(0, self.image_size - 1)
        return {
            "vision": vision,
            "touch": touch,
            "material": sc.material.numpy(),
            "hardness": mt.hardness[sc.material].numpy(),
            "roughness": mt.roughness[sc.material].numpy(),
            "grasp": sc.grasp.numpy(),
            "object": sc.obj.numpy(),
            "tip_px": tips,
            "contact_mask": mask,
            "meta": {
                "onset": [int(o) for o in sc.onset[:, 0]],  # the active probe's onset frame
                # every probe's contact point, the active first: (probes, 2) x, y in pixels
                "probe_px": [probe_px[i][sc.probed[i]].numpy() for i in range(len(sc.obj))],
            },
        }

    def _timing(
        self, onset: torch.Tensor, t: int, frames: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """For frame ``t`` of a stream of ``frames``: the time still to go before contact (0 once
        touching) and the press progress (0 before contact, rising to 1 at the last frame)."""
        time = (t + 1) / frames
        tau = (onset.float() + 1) / self.onset_slots
        before = (tau - time).clamp(min=0)
        after = ((time - tau + 1 / frames) / (1 - tau + 1 / frames)).clamp(0, 1)
        return before, torch.where(time >= tau - 1e-6, after, torch.zeros_like(after))

    def _render_vision(self, sc: Scenes, g: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(B, Nv, 3, S, S) uint8 camera frames and (B, Nv, 2) the active tip's pixel per frame."""
        b, slots = sc.appearance.shape
        s, nv = self.image_size, self.vision_frames
        lin = (torch.arange(s, dtype=torch.float32) + 0.5) / s
        yy, xx = lin.view(1, s, 1), lin.view(1, 1, s)
        bg_shade = 0.35 + 0.15 * torch.rand(b, 1, 1, 1, generator=g)
        img = bg_shade * (0.85 + 0.3 * yy.unsqueeze(0)).expand(b, 3, s, s).clone()
        phase = 2 * math.pi * torch.rand(b, slots, generator=g)
        radius = self.object_radius[sc.slot_object]
        shape = self.object_shape[sc.slot_object]
        tint = self.object_tint[sc.slot_object]  # (B, S, 3)
        colour_of = self._colour
        masks = []
        for j in range(slots):
            app = sc.appearance[:, j]
            rad = radius[:, j].view(b, 1, 1)
            p = (2.0 + 6.0 * shape[:, j]).view(b, 1, 1)
            dx = (xx - sc.centre[:, j, 0].view(b, 1, 1)).abs() / rad
            dy = (yy - sc.centre[:, j, 1].view(b, 1, 1)).abs() / rad
            rho = (dx**p + dy**p) ** (1 / p)  # (B, H, W): 1 at the object's edge
            mask = torch.sigmoid((1 - rho) * (rad * s / 1.5))
            masks.append(mask)
            obj = sc.slot_object[:, j]
            th = (self._pat_theta[app] + self.object_pat_dtheta[obj]).view(b, 1, 1)
            f = 2 * math.pi * (self._pat_freq[app] * self.object_pat_scale[obj]).view(b, 1, 1)
            stripes = torch.sin(
                xx * (f * torch.cos(th)) + (yy * (f * torch.sin(th)) + phase[:, j].view(b, 1, 1))
            )
            shade = (1.0 - 0.3 * rho.clamp(max=1.0) ** 2) * mask
            tex = (0.72 + 0.28 * stripes) * shade
            colour = (colour_of[app] * tint[:, j]).clamp(0, 1).view(b, 3, 1, 1)
            img = torch.addcmul(img * (1 - mask).unsqueeze(1), colour, tex.unsqueeze(1))
        half_w = 0.035
        red = torch.tensor([0.95, 0.1, 0.1]).view(1, 3, 1, 1).expand(b, 3, s, s)
        grey = torch.tensor(0.22).expand(b, 3, s, s)
        dark = torch.zeros(b, 3, s, s)
        vis = torch.empty(b, nv, 3, s, s)
        tips = np.empty((b, nv, 2), np.int64)
        for t in range(nv):
            frame = img.clone()
            for j in range(slots):
                on = sc.onset[:, j]
                px, py = sc.contact[:, j, 0], sc.contact[:, j, 1]
                before, after = self._timing(on, t, nv)
                tip_y = py - 0.18 * before + 0.025 * sc.press[:, j] * after
                if j == 0:
                    tips[:, t, 0] = (px * s).long().clamp(0, s - 1).numpy()
                    tips[:, t, 1] = (tip_y * s).long().clamp(0, s - 1).numpy()
                live = sc.probed[:, j].float().view(b, 1, 1)
                touching = ((on >= 0) & (after > 0)).float().view(b, 1, 1)
                ax = torch.sigmoid((half_w - (xx - px.view(b, 1, 1)).abs()) * (s * 1.5))
                tip = tip_y.view(b, 1, 1)
                body = ax * torch.sigmoid((tip - yy) * (s * 1.5)) * live
                d2 = (xx - px.view(b, 1, 1)) ** 2 + (yy - tip) ** 2
                tip_m = torch.sigmoid((half_w * 0.9 - d2.sqrt()) * (s * 1.5)) * live
                # in contact: a dark ring where the tip pushes into the object
                ring = (torch.exp(-(d2.sqrt() - 1.8 * half_w) ** 2 / (0.4 * half_w) ** 2)
                        * touching * live * masks[j])  # fmt: skip
                frame = frame.lerp(dark, (0.55 * ring).unsqueeze(1))
                frame = frame.lerp(grey, (body * (1 - tip_m)).unsqueeze(1))
                frame = frame.lerp(red, tip_m.unsqueeze(1))
            vis[:, t] = frame
        return self._to_uint8(vis, g), tips

    def _render_touch(self, sc: Scenes, g: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(B, Nt, 3, S, S) uint8 tactile frames of the active press and the last frame's contact."""
        b, s, nt = len(sc.feel), self.image_size, self.touch_frames
        lin = (torch.arange(s, dtype=torch.float32) + 0.5) / s
        u0, v0 = (lin * 2 - 1).view(1, 1, s, 1), (lin * 2 - 1).view(1, 1, 1, s)
        rot = sc.rotation.view(b, 1, 1, 1)
        u = u0 * torch.cos(rot) - v0 * torch.sin(rot)  # the sensor's frame, rotated a little
        v = u0 * torch.sin(rot) + v0 * torch.cos(rot)
        fc = sc.feel
        theta = (self._grat_theta[fc] + 0.15 * (torch.rand(b, generator=g) - 0.5)).view(b, 1, 1, 1)
        freq = (self._grat_freq[fc] * self.object_grat_scale[sc.obj]).view(b, 1, 1, 1)
        ph = 2 * math.pi * torch.rand(b, 1, 1, 1, generator=g)
        grating = torch.sin(math.pi * freq * (u * torch.cos(theta) + v * torch.sin(theta)) + ph)
        bf = 1.5 * freq
        bumps = (torch.cos(math.pi * bf * u + ph) * torch.cos(math.pi * bf * v - ph)).clamp(
            min=0
        ) ** 2
        smooth = self._noise_bank(g, b, 1)
        micro = (
            0.5 * grating
            + self._bump_amp[fc].view(b, 1, 1, 1) * bumps
            + self._noise_amp[fc].view(b, 1, 1, 1) * smooth
        )
        soft = 1.0 - self._hard_of_feel[fc].float().view(b, 1, 1, 1)
        curv = self.object_curv[sc.obj].view(b, 1, 1, 1) / (1.0 + 1.2 * soft)
        frac = torch.stack([self._timing(sc.onset[:, 0], t, nt)[1] for t in range(nt)], 1)
        d = (sc.press[:, 0].view(b, 1) * frac).view(b, nt, 1, 1)  # 0 before the onset
        cu, cv = sc.offset[:, 0].view(b, 1, 1, 1), sc.offset[:, 1].view(b, 1, 1, 1)
        profile = curv * (u0 - cu) ** 2 + curv * (v0 - cv) ** 2
        pen = (d * 0.6) - profile - 0.02 * (d == 0).float()  # no contact before the onset
        # Near an edge the object ends on the gel: pressing at its left edge, the object lies to
        # the right of the line v = -EDGE_U (v runs along the image's x axis, in the sensor's
        # frame), and mirrored on the right.
        side = (sc.place[:, 0] == 1).float() - (sc.place[:, 0] == 2).float()  # +1 left, -1 right
        side = side.view(b, 1, 1, 1)
        present = torch.where(
            side == 0, torch.ones_like(v), torch.sigmoid((side * v + EDGE_U) * 40)
        )
        pen = torch.where(present > 0.5, pen, pen.clamp(max=0) - 0.05)
        contact = torch.sigmoid(pen * 40) * (d > 0).float() * present
        height = torch.addcmul(pen.clamp(min=0) * present, contact, micro, value=0.06)
        hu = torch.zeros(b, nt, s, s)
        hv = torch.zeros(b, nt, s, s)
        torch.sub(height[..., 2:, :], height[..., :-2, :], out=hu[..., 1:-1, :])
        torch.sub(height[..., :, 2:], height[..., :, :-2], out=hv[..., :, 1:-1])
        hu.mul_(s / 4)
        hv.mul_(s / 4)
        nz = torch.mul(hu, hu).addcmul_(hv, hv).add_(1).rsqrt_()
        hu.mul_(nz)
        hv.mul_(nz)
        gain, lxy, lz = 0.55, 0.8, 0.6
        shared = torch.mul(nz, gain * lz).add_(contact, alpha=0.12)
        base = (0.45, 0.42, 0.50)
        tac = torch.empty(b, nt, 3, s, s)
        for c in range(3):
            az = 2 * math.pi * c / 3
            out = tac[:, :, c]
            torch.add(shared, hu, alpha=-gain * lxy * math.cos(az), out=out)
            out.add_(hv, alpha=-gain * lxy * math.sin(az)).add_(base[c] - gain * lz)
        spacing = 2.0 / 7
        mu = torch.add(u0 + spacing / 2, hu, alpha=-0.05).remainder_(spacing).sub_(spacing / 2)
        mv = torch.add(v0 + spacing / 2, hv, alpha=-0.05).remainder_(spacing).sub_(spacing / 2)
        dots = mu.mul_(mu).addcmul_(mv, mv).mul_(-1 / 0.03**2).exp_()
        tac.mul_(dots.mul_(-0.75).add_(1).unsqueeze(2))
        return self._to_uint8(tac, g), (pen[:, -1] > 0).numpy() & (d[:, -1] > 0).numpy()

    def summary(self) -> str:
        head = super().summary().splitlines()
        head[0] = head[0].replace(
            "Synthetic visual-tactile world:",
            f"Synthetic visual-tactile world v3 ({self.probes} probes in "
            f"{100 * (1 - self.single_probe_prob):.0f}% of scenes, jitter {self.jitter}):",
        )
        return "\n".join(head)
