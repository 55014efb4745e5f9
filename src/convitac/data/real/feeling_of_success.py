"""The Feeling of Success (Calandra et al. 2017): grasps seen by a Kinect and felt by two GelSights.

Tree as downloaded (``--data.root``): ``calandra_corl2017_000.h5 ... _037.h5``. Each file (written
with deepdish / PyTables) holds a root group ``data`` whose children ``i0, i1, ...`` are grasps
(sorted numerically here); image arrays are datasets (``kinectA_rgb_{before,during,after}``,
``gelsightA_*``, ``gelsightB_*``) and scalars are attributes (``is_gripping``, ``object_name`` as
bytes). As in the paper, only the ``during`` stage is used: vision is ``kinectA_rgb_during`` (one
frame), touch is GelSight A and B as a two-frame sequence; the label is ``grasp``
(1 = success). Decoding a file takes tens of seconds, so pixels are only ever read by
``convitac data prepare``; indexing reads attributes alone.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from convitac.config import DataConfig
from convitac.data.decode import optional_module
from convitac.data.formats.index import Entry, Frame, Problem
from convitac.errors import DataError, read_text

VISION_KEY = "kinectA_rgb_during"
TOUCH_KEYS = ("gelsightA_during", "gelsightB_during")


def _num(name: str) -> int:
    m = re.search(r"\d+", name)
    return int(m.group()) if m else -1


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if hasattr(value, "item"):
        return _text(value.item())
    return str(value)


def index(data: DataConfig, verify_images: bool = False) -> tuple[list[Entry], list[Problem]]:
    h5py = optional_module("h5py", "hdf5", "The Feeling of Success")

    if not data.root:
        raise DataError(
            "feeling_of_success needs data.root: the directory of calandra_corl2017_*.h5 files"
        )
    root = Path(data.root)
    problems: list[Problem] = []
    files = sorted(root.glob("*.h5"), key=lambda p: _num(p.stem)) if root.is_dir() else []
    if not files:
        return [], [Problem("missing_file", str(root / "calandra_corl2017_*.h5"), "no .h5 files")]
    entries = []
    for path in files:
        try:
            fh = h5py.File(path, "r")
        except OSError as e:
            problems.append(Problem("unreadable_file", str(path), str(e)[:80]))
            continue
        with fh:
            if "data" not in fh:
                problems.append(Problem("bad_layout", str(path), "no root group 'data'"))
                continue
            for name in sorted(fh["data"], key=_num):
                g = fh["data"][name]
                where = f"{path}:data/{name}"
                absent = [k for k in (VISION_KEY, *TOUCH_KEYS) if k not in g]
                if absent or "is_gripping" not in g.attrs:
                    problems.append(
                        Problem("missing_key", where, f"lacks {absent or ['is_gripping']}")
                    )
                    continue
                bad = [
                    k
                    for k in (VISION_KEY, *TOUCH_KEYS)
                    if g[k].ndim != 3 or 3 not in (g[k].shape[0], g[k].shape[-1])
                ]
                if bad:
                    problems.append(
                        Problem(
                            "bad_image",
                            where,
                            f"{bad[0]} has shape {g[bad[0]].shape}, expected (H, W, 3)",
                        )
                    )
                    continue
                label = int(bool(g.attrs["is_gripping"]))
                obj = _text(g.attrs.get("object_name", path.stem))
                grp = f"data/{name}"
                entries.append(
                    Entry(
                        unit=path.name,
                        vision=[Frame("h5", path, group=grp, key=VISION_KEY)],
                        touch=[Frame("h5", path, group=grp, key=k) for k in TOUCH_KEYS],
                        labels={"grasp": label},
                        meta={
                            "dataset": "feeling_of_success",
                            "object_id": obj,
                            "sequence_id": f"{path.stem}/{name}",
                            "frame": 0,
                            "split": "",
                        },
                    )
                )
    return entries, problems


def read_object_lists(path: Path) -> dict[str, list[str]]:
    """A protocol file ``{"train": [object names], "test": [...]}``."""
    lists = json.loads(read_text(path))
    if not isinstance(lists, dict) or not all(isinstance(v, list) for v in lists.values()):
        raise DataError(f"{path}: expected {{'train': [object names], 'test': [...]}}")
    return {k: [str(x) for x in v] for k, v in lists.items()}


# MViTac's object-wise split (Dave, Lygerakis, Rueckert 2024; lists from their dataset notebook):
# 32 training and 8 test objects; objects with only successes or only failures were dropped first.
MVITAC_OBJECTS = {
    "train": [
        "cinnamon",
        "potato",
        "aspirin",
        "red_turtle",
        "happy_fall_stone",
        "monster_truck",
        "soft_red_cube",
        "lime",
        "ogx_shampoo",
        "peanut_butter",
        "chocolate_shake",
        "webcam_box",
        "rubics_cube",
        "muffin",
        "red_bull",
        "purple_small_plastic_fruit",
        "onion",
        "soft_blue_hexagon",
        "plastic_cow",
        "fox_head",
        "small_coffe_cup",
        "lemon",
        "red_apple",
        "3d_printed_white_ball",
        "set_small_plastic_men_police_man",
        "dog_toy_ice_cream_cone",
        "playdoh_container",
        "bandaid_box",
        "emergency_stop_button_for_sawyer",
        "plastic_duck",
        "brown_paper_cup_2_upside",
        "mentos_gum_can",
    ],
    "test": [
        "international_travel_adapter",
        "3d_printed_blue_connector",
        "soft_zebra",
        "fake_flower_in_pot",
        "metal_can",
        "french_dip",
        "metal_cylinder_with_holes",
        "soft_beer_bottle_holder",
    ],
}

PROTOCOLS = {
    "default": ("random", "object-wise random split (data.test_fraction, data.split_seed)"),
    "mvitac": ("mvitac", "MViTac's 32 train / 8 test object lists (other objects are left out)"),
    "objects": (
        "objects",
        "explicit object lists from data.split_file (JSON {train: [...], test: [...]})",
    ),
}


def num_classes() -> dict[str, Any]:
    return {"grasp": 2}
