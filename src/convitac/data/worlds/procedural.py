"""A procedural visual-tactile world in which only the pair of modalities identifies the material.

What it models (DESIGN section 6):

* **Materials** have a *visual appearance* (colour and a printed pattern) and a *tactile
  micro-geometry* (a height field: a grating with a frequency and orientation, a bump lattice and
  smoothed noise), plus hardness and roughness. Materials come in **blocks of four**, a 2 x 2 of
  two appearances and two micro-geometries: material ``m = 4b + 2i + j`` has appearance ``2b + i``
  and feel ``2b + j``. Its *look-alike* is ``m ^ 1`` (same appearance, other feel) and its
  *feel-alike* ``m ^ 2`` (same feel, other appearance). Hardness and roughness are functions of
  the feel only (so they are felt, and differ from each other for every valid ``num_materials``).
* **Scenes** hold the touched object and ``distractors`` other objects. A tactile sensor (a grey
  bar with a red tip) comes down from the top of the image and presses the touched object; only
  that object's material is the label. With probability ``confuser_prob`` the first distractor is
  a *confuser*: an object of the block's other appearance (random feel), so the scene shows both
  appearances the touch is compatible with, and only the contact location says which one was
  touched. Other distractors are drawn uniformly over all materials. Nothing outside the touched
  object depends on which member of a look-alike pair was touched, so vision alone is capped at
  50% material accuracy; touch never sees the scene, so touch alone is capped at 50% too
  (:meth:`SyntheticWorld.limits` computes both from the generator's own sampling).
* **Splits** are part of the world: objects are assigned to train / val / test (stratified by
  material) and every distractor is drawn from the touched object's own split, so a held-out
  object never appears in a training scene in any role.
* **Touch** is rendered GelSight-style: the object's surface (a sphere of object-specific radius
  carrying the micro-geometry) is pressed into the gel over ``touch_frames`` frames of growing
  depth; softer materials spread into a larger contact area; the height field is shaded by three
  coloured lights, marker dots move with the gel, and pixel noise is added.
* **Grasp success** depends on friction (roughness), softness, press depth and the object's mass
  (its size in the image), with ``label_noise`` of the labels flipped.
* **Ground truth for explanations**: every sample's ``meta`` carries ``contact_px`` (the sensor
  tip's pixel position ``(x, y)`` in each camera frame) and ``contact_mask`` (the ``(H, W)`` bool
  contact region of the last tactile frame).

Every sample is a deterministic function of ``(seed, index)``: rendering happens in fixed chunks
with their own generators, so ``generate(n)`` returns a prefix of ``generate(m)`` for ``n <= m``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from convitac.data.sample import ArrayDataset
from convitac.data.worlds.limits import cross_fitted
from convitac.data.worlds.materials import (
    COLOURS,
    feel_alike,
    look_alike,
    material_table,
    object_factors,
    rendered_properties,
)
from convitac.errors import UserError

CHUNK = 256  # samples per rendering chunk; part of the determinism contract

SPLITS = ("train", "val", "test")


class SyntheticWorld:
    """Generator of visual-tactile samples. See the module docstring for what it models.

    Subclasses (world v3, the sim world) keep the materials, object splits, pools, scene sampler
    and chunked, prefix-stable generation, and render differently (``_render_chunk``).

    Args:
        num_materials: 8, 12 or 16 (blocks of four; with 4 materials hardness would have to equal
            roughness or its complement, since both may depend on the feel only).
        num_objects: distinct objects; object ``o`` is made of material ``o % num_materials``.
        image_size: side of the square vision and touch frames, in pixels.
        vision_frames: ``Nv``, camera frames of the approach and press.
        touch_frames: ``Nt``, tactile frames of the press.
        distractors: other objects in view.
        confuser_prob: probability that one distractor is the touched material's feel-alike.
        noise: pixel noise standard deviation on a 0..1 scale.
        label_noise: fraction of grasp labels flipped.
        seed: seeds everything.
        test_fraction, val_fraction: fractions of each material's objects held out for test and
            validation (at least one object each when the fraction is above zero).
        split_seed: seeds the object split.
    """

    chunk = CHUNK  # samples per rendering chunk (a subclass may render smaller ones)
    depth_range = (0.55, 1.0)  # press depth of the last tactile frame (world units)

    def __init__(
        self,
        num_materials: int = 8,
        num_objects: int = 64,
        image_size: int = 64,
        vision_frames: int = 3,
        touch_frames: int = 3,
        distractors: int = 2,
        confuser_prob: float = 0.9,
        noise: float = 0.03,
        label_noise: float = 0.1,
        seed: int = 0,
        test_fraction: float = 0.2,
        val_fraction: float = 0.2,
        split_seed: int = 0,
        shared: str = "block",
    ) -> None:
        if num_objects < num_materials:
            raise UserError(
                f"num_objects ({num_objects}) must be >= num_materials ({num_materials})"
            )
        if not 0 <= distractors <= 3:
            raise UserError(f"distractors must be in [0, 3], got {distractors}")
        if image_size < 16:
            raise UserError(f"image_size must be >= 16, got {image_size}")
        if vision_frames < 1 or touch_frames < 1:
            raise UserError("vision_frames and touch_frames must be >= 1")
        if not 0 <= confuser_prob <= 1:
            raise UserError(f"confuser_prob must be in [0, 1], got {confuser_prob}")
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
        g = torch.Generator().manual_seed(seed * 7919 + 1)
        # Hardness and roughness are functions of the feel class f = 2b + j: rough = j, and
        # hard = j XOR (b odd), so within every appearance one material is hard and one soft, and
        # hardness differs from roughness and from its complement whenever there are two blocks.
        self.materials = material_table(k, "felt")
        if shared != "block" and getattr(self, "version", 2) == 2:
            raise UserError(
                f"synthetic.shared {shared!r} needs world v3 or the sim world (world v2 has only "
                "'block')"
            )
        self.shared = shared
        self.object_material = torch.arange(num_objects) % k
        # What the camera and the sensor are shown of each object (the shared-information axis).
        self.factors = object_factors(self.object_material, k, shared, seed)
        self.object_appearance, self.object_feel = self.factors.appearance, self.factors.feel
        self._class_tables(g)
        # Objects: material, radius (fraction of image), surface curvature, mass, friction.
        og = torch.Generator().manual_seed(seed * 7919 + 2)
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
        self.test_fraction, self.val_fraction, self.split_seed = (
            test_fraction,
            val_fraction,
            split_seed,
        )
        self.object_split = self._split_objects(test_fraction, val_fraction, split_seed)
        self._pool, self._pool_size = self._object_pools()
        self._banks = self._make_banks()

    # ----------------------------------------------------------------------------------------
    def _class_tables(self, g: torch.Generator) -> None:
        """What each appearance class and each feel class is rendered with.

        Appearance: colour, stripe frequency (cycles per image) and orientation. Feel: grating
        frequency (cycles per sensor) and orientation, bump and noise amplitudes (from the feel's
        micro-roughness class). At ``block`` and ``none`` the two sets of classes are drawn
        independently (today's worlds). At ``most`` and ``all`` the shared class is carried by
        one physical property both sense: the printed stripes follow the felt grating (the same
        orientation, up to the sensor's fixed 0.3 rad mount, and the same frequency rank); the
        colour carries the camera's private part and the micro-roughness the sensor's.
        """
        fa = self.factors
        na, nf = fa.num_appearances, fa.num_feels
        _, rough_of_feel = rendered_properties(nf)
        if fa.level in ("block", "none"):
            self._colour = torch.tensor([c for _, c in COLOURS[:na]])  # (A, 3)
            self._pat_freq = torch.linspace(3.0, 7.0, na)[torch.randperm(na, generator=g)]
            self._pat_theta = torch.arange(na) * (math.pi / na)
            self._grat_freq = torch.linspace(4.0, 9.0, nf)[torch.randperm(nf, generator=g)]
            self._grat_theta = torch.arange(nf) * (math.pi / nf) + 0.3
        else:
            ns = fa.num_shared
            rank = torch.randperm(ns, generator=g).float() / max(ns - 1, 1)  # frequency rank
            theta = torch.arange(ns) * (math.pi / ns)
            of_app = torch.arange(na) // (na // ns)  # shared class of each appearance class
            of_feel = torch.arange(nf) // (nf // ns)
            self._colour = torch.tensor([COLOURS[a % len(COLOURS)][1] for a in range(na)])
            self._pat_freq = 3.0 + 4.0 * rank[of_app]
            self._pat_theta = theta[of_app]
            self._grat_freq = 4.0 + 5.0 * rank[of_feel]
            self._grat_theta = theta[of_feel] + 0.3
        self._bump_amp = 0.15 + 0.55 * rough_of_feel.float()
        self._noise_amp = 0.05 + 0.35 * rough_of_feel.float()

    def _split_objects(self, test_fraction: float, val_fraction: float, seed: int) -> torch.Tensor:
        """(num_objects,) split index (0 train, 1 val, 2 test), stratified by material."""
        if not 0 <= test_fraction < 1 or not 0 <= val_fraction < 1:
            raise UserError(
                f"test_fraction and val_fraction must be in [0, 1), got {test_fraction}, {val_fraction}"
            )
        g = torch.Generator().manual_seed(seed * 104729 + 17)
        split = torch.zeros(self.num_objects, dtype=torch.long)
        for mat in range(self.num_materials):
            objs = torch.nonzero(self.object_material == mat).flatten()
            objs = objs[torch.randperm(len(objs), generator=g)]
            n_test = max(1, round(test_fraction * len(objs))) if test_fraction > 0 else 0
            n_val = max(1, round(val_fraction * len(objs))) if val_fraction > 0 else 0
            if n_test + n_val >= len(objs):
                raise UserError(
                    f"material {mat} has {len(objs)} objects, too few for {n_test} test and "
                    f"{n_val} val objects plus one for training: raise num_objects "
                    f"(now {self.num_objects}) or lower the fractions"
                )
            split[objs[:n_test]] = 2
            split[objs[n_test : n_test + n_val]] = 1
        return split

    def _object_pools(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Objects of each (split, material), padded: ``pool[s, m, :size[s, m]]``."""
        k = self.num_materials
        size = torch.zeros(len(SPLITS), k, dtype=torch.long)
        width = int(torch.bincount(self.object_material).max())
        pool = torch.zeros(len(SPLITS), k, width, dtype=torch.long)
        for s_ in range(len(SPLITS)):
            for mat in range(k):
                objs = torch.nonzero(
                    (self.object_split == s_) & (self.object_material == mat)
                ).flatten()
                size[s_, mat] = len(objs)
                pool[s_, mat, : len(objs)] = objs
        return pool, size

    def split_indices(self, ds: ArrayDataset) -> dict[str, np.ndarray]:
        """Sample indices of ``ds`` (generated by this world) per split, by touched object."""
        obj = np.array([int(str(o)[3:]) for o in ds.object_ids])
        split = self.object_split.numpy()[obj]
        return {name: np.flatnonzero(split == i) for i, name in enumerate(SPLITS)}

    def sample_scene_materials(self, g: torch.Generator, mat: torch.Tensor) -> torch.Tensor:
        """Distractor materials ``(B, distractors)`` for touched materials ``mat`` (B,).

        The one place scene composition is drawn, shared by rendering and :meth:`limits`. Slot 0 is
        a confuser with probability ``confuser_prob``: the block's other appearance, random feel.
        Every other draw is uniform over all materials, whatever was touched.
        """
        b, k = len(mat), self.num_materials
        d_mat = torch.randint(k, (b, max(self.distractors, 1)), generator=g)
        if self.distractors:
            other_look = (mat ^ 2) ^ torch.randint(2, (b,), generator=g)  # (a', random feel)
            confuse = torch.rand(b, generator=g) < self.confuser_prob
            d_mat[:, 0] = torch.where(confuse, other_look, d_mat[:, 0])
        return d_mat[:, : self.distractors]

    def limits(self, num_scenes: int = 1_000_000, seed: int = 0) -> dict[str, dict[str, float]]:
        """Best achievable accuracy per task from one modality, the other, and both.

        Monte-Carlo over scene draws made by :meth:`sample_scene_materials` (the generator's own
        sampling). What each modality can observe, for an object it has never seen (object
        attributes such as tint, size, shape and curvature are drawn independently of the
        material, so they carry no label information on held-out objects):

        * vision: the touched object's appearance class (the contact is visible) and the
          appearance classes of the distractors (positions are drawn independently of materials);
        * touch: the touched object's feel class (which fixes grating, bumps, noise amplitude,
          hardness and hence the contact spread, and roughness);
        * both: the material itself, i.e. 1.0 for the material properties.

        The estimate is cross-fitted, so it is not biased upwards the way the plug-in maximum is:
        the scenes are split in two halves, the best rule (the most frequent label of each
        observation) is read off one half and scored on the other, both ways, and averaged.
        ``error_<column>`` is three binomial standard errors of that column (a 99.7% half-width).
        Grasp depends on continuous quantities (press depth, size): see :meth:`_grasp_limits`.
        """
        mt = self.materials
        keys, mat = self.material_keys(num_scenes, seed)
        out: dict[str, dict[str, float]] = {}
        for task, y in (
            ("material", mat),
            ("hardness", mt.hardness[mat]),
            ("roughness", mt.roughness[mat]),
        ):
            out[task] = cross_fitted(keys, y)
        out["grasp"] = self._grasp_limits(num_scenes, seed)
        return out

    def material_keys(
        self, num_scenes: int = 1_000_000, seed: int = 0
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """What each modality observes of the material, as integer keys per Monte-Carlo scene
        (``vision``, ``touch``, ``both``), and the touched material: the observations
        :meth:`limits` and :meth:`shared_information` read."""
        g = torch.Generator().manual_seed(seed)
        go = torch.Generator().manual_seed(seed + 7)  # which object of each material (own stream)
        mat = torch.randint(self.num_materials, (num_scenes,), generator=g)
        d_mat = self.sample_scene_materials(g, mat)
        app, feel = self.object_appearance, self.object_feel
        d_app = app[self.object_of(d_mat, go)].sort(1).values  # multiset
        a = int(app.max()) + 1
        obj = self.object_of(mat, go)
        code = app[obj].clone()
        for c in range(d_app.shape[1]):
            code = code * a + d_app[:, c]
        return {"vision": code, "touch": feel[obj], "both": mat}, mat

    def shared_information(self, num_scenes: int = 1_000_000, seed: int = 0) -> dict[str, float]:
        """How much of the material the two modalities share, in bits.

        - ``material_bits``: the material's entropy (``log2 K``, materials uniform);
        - ``shared_bits``: what both the appearance class and the feel class determine (the
          ``shared`` level's shared class, exact from the generative factors);
        - ``pair_bits``: the mutual information between what one camera frame and one tactile
          frame show of the material (Monte-Carlo over the scene sampler, plug-in): below
          ``shared_bits`` where the camera does not say which object is felt.
        """
        from convitac.data.worlds.limits import mutual_information_bits

        keys, _ = self.material_keys(num_scenes, seed)
        return {
            "material_bits": math.log2(self.num_materials),  # materials are drawn uniformly
            "shared_bits": self._shared_entropy(),
            "pair_bits": mutual_information_bits(keys["vision"], keys["touch"]),
        }

    def _shared_entropy(self) -> float:
        """Entropy (bits) of the shared class of a uniformly drawn material."""
        from convitac.data.worlds.limits import entropy_bits

        first = torch.arange(self.num_materials)  # object m is made of material m
        return entropy_bits(self.factors.shared[first])  # a function of the material alone

    def shared_classes(self, object_ids: Any) -> torch.Tensor:
        """(N,) the shared class of each sample, from its ``object_id`` meta (``objNNN``)."""
        obj = torch.tensor([int(str(o)[3:]) for o in object_ids])
        return self.factors.shared[obj]

    def val_shared(self, num_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The shared class and the material of each val sample among the first
        ``num_samples`` (from the touched objects alone: nothing is rendered)."""
        obj = torch.cat(
            [self._touched_objects(c) for c in range((num_samples - 1) // self.chunk + 1)]
        )[:num_samples]
        obj = obj[self.object_split[obj] == 1]
        return self.factors.shared[obj], self.object_material[obj]

    def object_of(self, mat: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        """A uniformly drawn object of each material in ``mat`` (any shape; objects ``m``,
        ``m + K``, ``m + 2K``, ... are made of material ``m``)."""
        k = self.num_materials
        count = (self.num_objects - 1 - mat) // k + 1
        pick = (torch.rand(mat.shape, generator=g) * count).long()
        return mat + k * pick

    def _grasp_limits(self, num_scenes: int, seed: int) -> dict[str, float]:
        """Grasp's caps: vision sees the touched object's appearance and size, touch its feel and
        the press depth; both see all. Continuous quantities binned into 8 levels (the best binned
        rule: a lower bound of the optimum, approaching it as bins refine)."""
        from convitac.data.worlds.limits import binned, combine

        g = torch.Generator().manual_seed(seed + 1)
        obj = torch.randint(self.num_objects, (num_scenes,), generator=g)
        lo, hi = self.depth_range
        depth = lo + (hi - lo) * torch.rand(num_scenes, generator=g)
        grasp = (self._grip_margin(obj, depth) > self._grasp_tau).long()
        flip = torch.rand(num_scenes, generator=g) < self.label_noise
        grasp = torch.where(flip, 1 - grasp, grasp)
        mat = self.object_material[obj]
        size = binned(self.object_radius[obj], 8, 0.13, 0.20)
        depth_bin = binned(depth, 8, lo, hi)
        keys = {
            "vision": combine(self.object_appearance[obj], size),
            "touch": combine(self.object_feel[obj], depth_bin),
            "both": combine(mat, depth_bin, size),
        }
        return cross_fitted(keys, grasp)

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
            f"{self.distractors} distractors (confuser p={self.confuser_prob}), seed {self.seed}, "
            f"objects train/val/test "
            + "/".join(str(int((self.object_split == i).sum())) for i in range(len(SPLITS))),
            f"{'id':>3} {'material':<18} {'hard':>4} {'rough':>5} {'looks like':>10} {'feels like':>10}",
        ]
        mt = self.materials
        for m in range(k):
            rows.append(
                f"{m:>3} {mt.names[m]:<18} {int(mt.hardness[m]):>4} {int(mt.roughness[m]):>5} "
                f"{look_alike(m, k):>10} {feel_alike(m, k):>10}"
            )
        lim = self.limits(50_000)["material"]
        rows.append(
            "Best possible material accuracy (Monte-Carlo over scenes): vision only "
            f"{lim['vision']:.3f} +/- {lim['error_vision']:.3f}, touch only {lim['touch']:.3f} "
            f"+/- {lim['error_touch']:.3f}, both {lim['both']:.3f}"
        )
        return "\n".join(rows)

    def generate(self, num_samples: int, start: int = 0) -> ArrayDataset:
        """Render samples ``start .. start + num_samples - 1`` as an :class:`ArrayDataset`."""
        if num_samples < 1:
            raise UserError(f"num_samples must be >= 1, got {num_samples}")
        s = self.image_size
        vision = np.empty((num_samples, self.vision_frames, 3, s, s), np.uint8)
        touch = np.empty((num_samples, self.touch_frames, 3, s, s), np.uint8)
        labels = {
            t: np.empty(num_samples, np.int64)
            for t in ("material", "hardness", "roughness", "grasp")
        }
        objects = np.empty(num_samples, np.int64)
        tips = np.empty((num_samples, self.vision_frames, 2), np.int64)
        masks = np.empty((num_samples, s, s), np.bool_)
        extra: dict[str, list[Any]] = {}  # a world's own per-sample meta (chunk["meta"])
        end, size = start + num_samples, self.chunk
        for c0 in range((start // size) * size, end, size):
            chunk = self._render_chunk(c0 // size)
            lo, hi = max(c0, start), min(c0 + size, end)
            src = slice(lo - c0, hi - c0)
            dst = slice(lo - start, hi - start)
            vision[dst] = chunk["vision"][src]
            touch[dst] = chunk["touch"][src]
            for t in labels:
                labels[t][dst] = chunk[t][src]
            objects[dst] = chunk["object"][src]
            tips[dst] = chunk["tip_px"][src]
            masks[dst] = chunk["contact_mask"][src]
            for key, values in chunk.get("meta", {}).items():
                extra.setdefault(key, []).extend(values[src])
        meta: dict[str, list[Any]] = {
            "dataset": ["synthetic"] * num_samples,
            "object_id": [f"obj{o:03d}" for o in objects],
            "sequence_id": [f"seq{start + i:06d}" for i in range(num_samples)],
            "frame": [0] * num_samples,
            "contact_px": [tips[i] for i in range(num_samples)],  # (Nv, 2) x, y per camera frame
            "contact_mask": [masks[i] for i in range(num_samples)],  # (H, W) last tactile frame
            **extra,
        }
        return ArrayDataset(vision=vision, touch=touch, labels=labels, meta=meta)

    # ----------------------------------------------------------------------------------------
    def _render_chunk(self, chunk_index: int) -> dict[str, Any]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + chunk_index * 7 + 11)
        b, s = CHUNK, self.image_size
        mt = self.materials
        obj = self._touched_objects(chunk_index)
        mat = self.object_material[obj]  # (B,)

        # Scene layout: slot 0 is the touched object; slots are jittered quadrant centres.
        n_obj = 1 + self.distractors
        quad = torch.stack([torch.randperm(4, generator=g)[:n_obj] for _ in range(b)])  # (B, n_obj)
        cx = 0.27 + 0.46 * (quad % 2).float() + 0.05 * (torch.rand(b, n_obj, generator=g) - 0.5)
        cy = 0.30 + 0.44 * (quad // 2).float() + 0.05 * (torch.rand(b, n_obj, generator=g) - 0.5)
        # Distractors: materials from the shared sampler, then an object of that material from the
        # touched object's own split (a held-out object never appears in a training scene).
        d_mat = self.sample_scene_materials(g, mat)  # (B, d)
        split = self.object_split[obj][:, None].expand_as(d_mat)
        size = self._pool_size[split, d_mat]
        pick = (torch.rand(d_mat.shape, generator=g) * size).long()
        other = self._pool[split, d_mat, pick]  # (B, d)
        scene_mat = torch.cat([mat[:, None], d_mat], 1)  # (B, n_obj)
        scene_obj = torch.cat([obj[:, None], other], 1)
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
        half_w = 0.04  # a small contact cue: the sensor is a thin bar with a small tip
        vis = torch.empty(b, nv, 3, s, s)
        red = torch.tensor([0.95, 0.1, 0.1]).view(1, 3, 1, 1).expand(b, 3, s, s)
        grey = torch.tensor(0.22).expand(b, 3, s, s)
        ax = torch.sigmoid((half_w - (xx - px.view(b, 1, 1)).abs()) * (s * 1.5))  # (B, 1, W)
        tip_y = torch.stack([py - 0.12 * (nv - 1 - t) / max(nv - 1, 1) for t in range(nv)], 1)
        tip_px = (torch.stack([px[:, None].expand(b, nv), tip_y], 2) * s).long().clamp_(0, s - 1)
        for t in range(nv):
            tip = tip_y[:, t].view(b, 1, 1)  # the sensor descends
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
            "scene_object": scene_obj.numpy(),
            "centres": torch.stack([cx, cy], 2).numpy(),
            "radius": radius.numpy(),
            "tip_px": tip_px.numpy(),  # (B, Nv, 2) x, y in pixels
            "contact_mask": (pen[:, -1] > 0).numpy(),  # (B, H, W), last tactile frame
        }

    def _touched_objects(self, chunk_index: int) -> torch.Tensor:
        """(CHUNK,) the touched object of each sample of a chunk: objects are visited in shuffled
        rounds (one generator per round), so counts stay balanced."""
        first, b = chunk_index * self.chunk, self.chunk
        obj = torch.empty(b, dtype=torch.long)
        for r in range(first // self.num_objects, (first + b - 1) // self.num_objects + 1):
            perm = torch.randperm(
                self.num_objects, generator=torch.Generator().manual_seed(self.seed * 31 + r)
            )
            for j in range(self.num_objects):
                i = r * self.num_objects + j - first
                if 0 <= i < b:
                    obj[i] = perm[j]
        return obj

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

    def render_debug(self, chunk_index: int = 0) -> dict[str, Any]:
        """One raw chunk with scene geometry (contact point, object centres); for tests."""
        return self._render_chunk(chunk_index)
