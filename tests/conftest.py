import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch

torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="session")
def tiny_world():
    from convitac.data.worlds.procedural import SyntheticWorld

    return SyntheticWorld(
        num_materials=8, num_objects=24, image_size=32, vision_frames=2, touch_frames=2, seed=3
    )


@pytest.fixture(scope="session")
def tiny_data(tiny_world):
    return tiny_world.generate(300)
