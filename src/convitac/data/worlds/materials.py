"""Materials in blocks of four, shared by every synthetic world.

A block is a 2 x 2 of two appearances and two feels: material ``m = 4b + 2i + j`` has appearance
``2b + i`` and feel ``2b + j``. Its *look-alike* is ``m ^ 1`` (same appearance, other feel) and its
*feel-alike* ``m ^ 2`` (same feel, other appearance), so neither modality alone names the
material. Two label rules for hardness and roughness:

``felt`` (procedural world v2)
    both are functions of the feel class (``rough = j``, ``hard = j XOR (b odd)``): what a tactile
    sensor measures; touch alone decides them.
``paired`` (v3 and the sim world)
    ``hard = i XOR j`` and ``rough = i XOR j XOR (b odd)``: look-alikes differ and feel-alikes
    differ, so each needs both modalities (a single modality is at chance on them) while they
    remain different labels. The rendered stiffness and micro-roughness still follow the feel
    (:func:`rendered_properties`), so no pixel tells a single modality the label.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from convitac.errors import UserError

VALID_MATERIALS = (8, 12, 16)
LABEL_RULES = ("felt", "paired")
COLOURS = [
    ("ochre", (0.80, 0.60, 0.25)),
    ("teal", (0.20, 0.60, 0.60)),
    ("crimson", (0.75, 0.20, 0.25)),
    ("slate", (0.40, 0.45, 0.60)),
    ("olive", (0.50, 0.55, 0.20)),
    ("violet", (0.55, 0.35, 0.70)),
    ("sand", (0.85, 0.78, 0.55)),
    ("umber", (0.45, 0.30, 0.20)),
]
FEELS = ["ridged", "pitted", "grooved", "pebbled", "combed", "dimpled", "ribbed", "knurled"]


def look_alike(m: int, num_materials: int = 8) -> int:
    """The material that looks exactly like ``m`` but feels different."""
    return m ^ 1


def feel_alike(m: int, num_materials: int = 8) -> int:
    """The material that feels exactly like ``m`` but looks different."""
    return m ^ 2


@dataclass(frozen=True)
class MaterialTable:
    """Per-material properties, each a tensor indexed by material id."""

    appearance: torch.Tensor  # (K,) appearance class
    feel: torch.Tensor  # (K,) micro-geometry class
    hardness: torch.Tensor  # (K,) 1 = hard, 0 = soft
    roughness: torch.Tensor  # (K,) 1 = rough, 0 = smooth
    names: tuple[str, ...]


def rendered_properties(num_feels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(hard_of_feel, rough_of_feel)``: the stiffness and micro-roughness classes each feel is
    rendered with (the ``felt`` labels). Both vary within every appearance."""
    f = torch.arange(num_feels)
    return (f % 2) ^ ((f // 2) % 2), f % 2


def material_table(num_materials: int, rule: str = "felt") -> MaterialTable:
    """The block structure for ``num_materials`` (8, 12 or 16) with labels by ``rule``."""
    if num_materials not in VALID_MATERIALS:
        raise UserError(
            f"num_materials must be one of {VALID_MATERIALS} (blocks of four), got {num_materials}"
        )
    if rule not in LABEL_RULES:
        raise UserError(f"label rule must be one of {LABEL_RULES}, got {rule!r}")
    m = torch.arange(num_materials)
    block, i, j = m // 4, (m // 2) % 2, m % 2
    appearance, feel = 2 * block + i, 2 * block + j
    hard_of_feel, rough_of_feel = rendered_properties(num_materials // 2)
    if rule == "felt":
        hardness, roughness = hard_of_feel[feel], rough_of_feel[feel]
    else:
        hardness, roughness = i ^ j, i ^ j ^ (block % 2)
    names = tuple(
        f"{COLOURS[int(appearance[k])][0]}-{FEELS[int(feel[k])]}" for k in range(num_materials)
    )
    return MaterialTable(appearance, feel, hardness, roughness, names)


# ---- how much of a material both modalities carry ---------------------------------------------
SHARED_LEVELS = ("none", "block", "most", "all")


@dataclass(frozen=True)
class ObjectFactors:
    """What the camera and the tactile sensor are shown of each object, at one ``shared`` level.

    ``appearance[o]`` is the class the camera renders for object ``o``, ``feel[o]`` the class the
    sensor renders, ``shared[o]`` the part of its material that both determine (the *shared
    class*: a function of the appearance class and, equally, of the feel class). With material
    ``m = 4b + 2i + j`` (``nb = K / 4`` blocks) and a per-object *print* ``u`` where a level needs
    one:

    ``none``
        appearance ``2u + i``, feel ``2((u + b) mod nb) + j`` with ``u`` uniform in ``0..nb-1``:
        the block is a one-time pad split between the two (either alone says nothing of ``b``),
        so the modalities share no material information (shared class constant, 0 bits);
    ``block`` (today's worlds, the default)
        appearance ``2b + i``, feel ``2b + j``: both carry the block, ``log2 nb`` bits;
    ``most``
        appearance ``4b + 2i + u``, feel ``4b + 2i + (u XOR j)`` with ``u`` a fair bit: both carry
        ``(b, i)``, ``log2 K - 1`` bits; ``j`` needs the two together;
    ``all``
        appearance = feel = ``m``: each modality alone names the material (its single-modality
        limit is 1; ``data limits`` says so).

    Labels never change with the level (they are functions of the material), so every level
    keeps the tasks; the single-modality limits move with it and are computed from the sampler.
    """

    level: str
    appearance: torch.Tensor  # (O,) appearance class per object
    feel: torch.Tensor  # (O,) feel class per object
    shared: torch.Tensor  # (O,) shared class per object
    num_appearances: int
    num_feels: int
    num_shared: int


def object_factors(
    object_material: torch.Tensor, num_materials: int, level: str = "block", seed: int = 0
) -> ObjectFactors:
    """Each object's appearance, feel and shared class at ``level`` (see :class:`ObjectFactors`).

    ``block`` draws nothing (today's worlds, sample for sample); the others draw the per-object
    print ``u`` from their own generator, balanced within each material.
    """
    if level not in SHARED_LEVELS:
        raise UserError(
            f"synthetic.shared must be one of {', '.join(SHARED_LEVELS)}; got {level!r}"
        )
    k, m = num_materials, object_material
    nb = k // 4
    b, i, j = m // 4, (m // 2) % 2, m % 2
    if level == "block":
        return ObjectFactors(level, 2 * b + i, 2 * b + j, b, k // 2, k // 2, nb)
    if level == "all":
        return ObjectFactors(level, m.clone(), m.clone(), m.clone(), k, k, k)
    g = torch.Generator().manual_seed(seed * 7919 + 41)
    n_print = nb if level == "none" else 2
    u = torch.empty_like(m)
    for mat in range(k):  # balanced: each material's objects cycle through the prints
        objs = torch.nonzero(m == mat).flatten()
        u[objs] = torch.randperm(len(objs), generator=g) % n_print
    if level == "none":
        return ObjectFactors(
            level, 2 * u + i, 2 * ((u + b) % nb) + j, torch.zeros_like(m), k // 2, k // 2, 1
        )
    return ObjectFactors(level, 4 * b + 2 * i + u, 4 * b + 2 * i + (u ^ j), 2 * b + i, k, k, k // 2)


def shared_bits(num_materials: int, level: str) -> float:
    """Bits of a (uniformly drawn) material that the camera and the touch both carry at ``level``."""
    if level not in SHARED_LEVELS:
        raise UserError(f"shared level must be one of {SHARED_LEVELS}, got {level!r}")
    return {
        "none": 0.0,
        "block": math.log2(num_materials // 4),
        "most": math.log2(num_materials // 2),
        "all": math.log2(num_materials),
    }[level]
