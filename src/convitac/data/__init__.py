"""Data: one sample schema, the synthetic world, the folder format and the real datasets.

The classes are imported when first used (PEP 562): importing a torch-free submodule such as
``convitac.data.decode`` (what ``predict --runtime onnxruntime`` reads images with) must not load
torch through this package's ``__init__``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from convitac.config import Config, DataConfig, SyntheticConfig
from convitac.errors import DataError, UserError
from convitac.registry import DATASETS

if TYPE_CHECKING:
    from convitac.data.formats.folder import FolderDataset
    from convitac.data.loader import BatchLoader
    from convitac.data.sample import ArrayDataset, Sample, collate, make_sample
    from convitac.data.worlds.procedural import SyntheticWorld

_LAZY = {
    "FolderDataset": "convitac.data.formats.folder",
    "BatchLoader": "convitac.data.loader",
    "ArrayDataset": "convitac.data.sample",
    "Sample": "convitac.data.sample",
    "collate": "convitac.data.sample",
    "make_sample": "convitac.data.sample",
    "SyntheticWorld": "convitac.data.worlds.procedural",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'convitac.data' has no attribute {name!r}")


__all__ = [
    "ArrayDataset",
    "BatchLoader",
    "DataError",
    "FolderDataset",
    "Sample",
    "SyntheticWorld",
    "collate",
    "create_dataset",
    "make_sample",
    "world_from_config",
]


def world_from_config(data: DataConfig, synthetic: SyntheticConfig) -> SyntheticWorld:
    """The synthetic world ``synthetic`` describes (``world``, ``version`` and its settings).

    ``contact: single`` is one knob for an unambiguous contact: the touched object alone in view
    and one probe pressing it (``distractors`` 0, ``probes`` 1), whatever those keys say.
    """
    single = synthetic.contact == "single"
    kwargs: dict[str, Any] = dict(
        num_materials=synthetic.num_materials,
        num_objects=synthetic.num_objects,
        image_size=data.image_size,
        vision_frames=data.vision_frames,
        touch_frames=data.touch_frames,
        distractors=0 if single else synthetic.distractors,
        confuser_prob=synthetic.confuser_prob,
        noise=synthetic.noise,
        label_noise=synthetic.label_noise,
        seed=synthetic.seed,
        test_fraction=data.test_fraction,
        val_fraction=data.val_fraction,
        split_seed=data.split_seed,
    )
    if synthetic.shared != "block":  # today's worlds are built exactly as before
        kwargs["shared"] = synthetic.shared
    if synthetic.world == "sim":
        from convitac.data.worlds.sim.world import SimWorld

        return SimWorld(
            **kwargs,
            nuisance=synthetic.nuisance,
            urdf_share=synthetic.urdf_share,
            feel_strength=synthetic.feel_strength,
            cache=synthetic.cache,
            workers=synthetic.workers,
        )
    if synthetic.version == 2:
        from convitac.data.worlds.procedural import SyntheticWorld

        return SyntheticWorld(**kwargs)
    from convitac.data.worlds.probes import ProbeWorld

    return ProbeWorld(
        **kwargs,
        probes=1 if single else synthetic.probes,
        single_probe_prob=1.0 if single else synthetic.single_probe_prob,
        jitter=synthetic.jitter,
    )


@DATASETS.register("synthetic")
def _synthetic(data: DataConfig, synthetic: SyntheticConfig) -> dict[str, Any]:
    world = world_from_config(data, synthetic)
    ds = world.generate(synthetic.num_samples)
    # The world's own object split: distractors were drawn from the touched object's split.
    return {name: ds.subset(i) for name, i in world.split_indices(ds).items() if len(i)}


@DATASETS.register("folder")
def _folder(data: DataConfig, synthetic: SyntheticConfig) -> dict[str, Any]:
    if not data.root:
        raise UserError("dataset 'folder' needs data.root (the folder holding manifest.csv)")
    from convitac.data.formats.folder import FolderDataset

    full = FolderDataset(
        data.root,
        image_size=data.image_size,
        skip_missing=data.skip_missing,
        allow_duplicates=data.allow_duplicates,
        allow_outside_root=data.allow_outside_root,
    )
    from convitac.data.splits import carve_val

    groups = [r["group"] for r in full.rows]
    idx = carve_val(full.splits(), groups, data.val_fraction, data.split_seed, str(full.manifest))
    out = {name: full.to_arrays(i) for name, i in idx.items() if len(i)}
    if full.skipped:
        print(
            f"skipped {len(full.skipped)} sample(s) with missing or unreadable files "
            f"(data.skip_missing true), e.g. {full.skipped[0]}"
        )
    return out


def create_dataset(cfg: Config | None = None, **overrides: Any) -> dict[str, Any]:
    """Build the splits (``{"train": ..., "test": ...}``) that ``cfg.data`` describes.

    ``create_dataset(dataset="synthetic", image_size=32)`` sets ``data.*`` keys directly.
    """
    from convitac.config import build_config, override

    cfg = cfg or build_config()
    for key, value in overrides.items():
        override(cfg, key if "." in key else f"data.{key}", value)
    _ensure_real_datasets()
    return DATASETS.create(cfg.data.dataset, data=cfg.data, synthetic=cfg.synthetic)


def _ensure_real_datasets() -> None:
    """Import the real-dataset registry entries (kept lazy: h5py and PyAV load only when used)."""
    import convitac.data.real  # noqa: F401
