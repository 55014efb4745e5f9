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
