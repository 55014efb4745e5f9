"""The contact sheet marks where the contact is: a ring at the contact pixel of every camera frame
and the outline of the last tactile frame's contact mask."""

import numpy as np
import torch
from PIL import Image

from convitac.viz.contact_sheet import _LABEL_W, contact_sheet


def _sample(contact: bool) -> dict:
    mask = np.zeros((16, 16), dtype=bool)
    mask[4:12, 4:12] = True
    meta = {"object_id": "o", "contact_px": np.array([[8, 8], [8, 8]]), "contact_mask": mask}
    return {
        "vision": torch.zeros(2, 3, 16, 16, dtype=torch.uint8),
        "touch": torch.zeros(2, 3, 16, 16, dtype=torch.uint8),
        "labels": {"material": 0, "hardness": 0, "roughness": 0, "grasp": 0},
        "meta": meta if contact else {"object_id": "o"},
    }


def test_the_contact_is_marked_where_the_meta_says(tmp_path):
    for contact in (True, False):
        out = contact_sheet([_sample(contact)], tmp_path / f"{contact}.png", scale=2)
        arr = np.asarray(Image.open(out))
        frame_v0 = arr[16 : 16 + 32, _LABEL_W : _LABEL_W + 32]
        last_touch = arr[16 : 16 + 32, _LABEL_W + 2 * 32 + 8 + 32 : _LABEL_W + 2 * 32 + 8 + 64]
        first_touch = arr[16 : 16 + 32, _LABEL_W + 2 * 32 + 8 : _LABEL_W + 2 * 32 + 8 + 32]
        assert (frame_v0 == 255).any() == contact  # the ring around (8, 8)
        assert frame_v0[16, 16].max() == 0  # a ring, not a dot: its centre stays as it was
        assert (last_touch == 255).any() == contact  # the mask's outline
        assert last_touch[16, 16].max() == 0  # the outline, not the filled mask
        assert not (first_touch == 255).any()  # only the last tactile frame has the mask
