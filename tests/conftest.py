import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch

# Under pytest-xdist (`make test` runs a worker per core) each worker and the commands it starts
# get their share of the cores, so the workers do not oversubscribe them.
if workers := int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0")):
    share = max(1, (os.cpu_count() or 1) // workers)
    os.environ["OMP_NUM_THREADS"] = str(share)
    torch.set_num_threads(share)
else:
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


@pytest.fixture(scope="session")
def load_benchmark():
    """``load_benchmark("name")``: the script ``benchmarks/name.py`` imported as a module (the
    benchmarks are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
