import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# The sim world's Taxim kernels are JAX functions compiled in each process that builds a scene
# (about 5 s): kept in one on-disk cache, a second scene (another worker, a command the tests
# start, a fresh scene) loads them instead. Each compile is well under JAX's default 1 s floor.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "convitac-tests-jax")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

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


# Every run directory gets curves.png and confusion.png. Drawn with matplotlib they take about 0.6 s
# of a test-sized run's 1 s, so in the test process they are drawn only for the tests that ask for
# ``draws`` (the pictures' own tests); the commands tests start as subprocesses still draw them.
_DRAW = {"on": False}


@pytest.fixture(scope="session", autouse=True)
def _run_pictures_only_where_asked():
    from convitac.viz import run_plots

    real = {name: getattr(run_plots, name) for name in ("plot_curves", "plot_confusion")}

    def gated(name):
        def call(*args, **kwargs):
            return real[name](*args, **kwargs) if _DRAW["on"] else None

        return call

    patch = pytest.MonkeyPatch()
    for name in real:
        patch.setattr(run_plots, name, gated(name))
    yield
    patch.undo()


@pytest.fixture
def draws():
    """The run pictures are drawn during this test (see ``_run_pictures_only_where_asked``)."""
    _DRAW["on"] = True
    yield
    _DRAW["on"] = False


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
