"""Typed configuration: dataclasses, YAML presets and dotted command-line overrides.

A run is described by one :class:`Config`. Presets are YAML files holding any subset of its
sections; ``--model.fusion sws`` style overrides are applied on top. Unknown keys are errors that
name the key and list the valid ones (nanoGPT's rule: a typo must never be silently ignored).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Union

import yaml

from convitac.errors import MissingFileError, UserError, read_text

TASKS = ("material", "hardness", "roughness", "grasp")
# What `convitac demo --quick` sets: a smoke test in seconds, not a result.
DEMO_QUICK = {
    "synthetic.num_samples": 256,
    "synthetic.num_objects": 24,
    "data.image_size": 32,
    "data.vision_frames": 2,
    "data.touch_frames": 2,
    "model.name": "test_convitac",
    "contrastive.encoder": "test_vit",
    "contrastive.epochs": 1,
    "train.epochs": 1,
}


@dataclass
class DataConfig:
    """Where samples come from and how they are shaped."""

    dataset: str = "synthetic"  # a name from `convitac list datasets`
    root: str | None = None  # dataset directory (real datasets and `folder`)
    cache: str | None = None  # a `convitac data prepare` cache directory, read by memory map
    protocol: str = "default"  # named split protocol of the dataset
    task: str = "material"  # material | hardness | roughness | grasp
    image_size: int = 64  # frames are resized to image_size x image_size
    vision_frames: int = 3  # Nv
    touch_frames: int = 3  # Nt
    frame_stride: int = 1  # step between frames of one sequence (real video data)
    window_stride: int = 1  # lerobot: camera frames between consecutive windows' last frames
    vision_key: str | None = None  # lerobot: the camera feature, e.g. observation.images.cam
    touch_key: str | None = None  # lerobot: the tactile camera feature(s), two as KEY1,KEY2
    labels: str = "task"  # lerobot: task (episode task string) | feature:NAME | a per-episode CSV
    label_map: str | None = None  # lerobot: JSON/YAML {task string or value: class name}
    background: str = "none"  # touch background subtraction: none | first (frame) | IMAGE path
    normalize: str = "imagenet"  # imagenet | dataset: per-modality statistics of the train split
    test_fraction: float = 0.2  # share of objects held out for test (random protocols, synthetic)
    val_fraction: float = 0.2  # share for validation (synthetic: of all objects; real: of train's)
    split_seed: int = 0
    split_file: str | None = None  # explicit split list (dataset specific)
    properties_csv: str | None = None  # per-object hardness/roughness labels (ObjectFolder Real)
    skip_missing: bool = False  # skip and count bad samples instead of failing
    allow_duplicates: bool = False  # folder: drop rows listing the same frames (warn)
    allow_outside_root: bool = False  # folder: allow frame paths outside the manifest's folder
    num_workers: int = 0


@dataclass
class SyntheticConfig:
    """The synthetic visual-tactile worlds (see :mod:`convitac.data.worlds`)."""

    world: str = "procedural"  # procedural (drawn in numpy/torch) | sim (pybullet + Taxim, extra)
    version: int = 3  # procedural world: 3 (several probes, needs correspondence) or 2 (one probe)
    num_samples: int = 3000
    num_objects: int = 400  # distinct physical objects; splits are by object
    num_materials: int = 8  # 8, 12 or 16: blocks of 2 appearances x 2 micro-geometries
    shared: str = "block"  # none | block | most | all: how much of the material both modalities see
    contact: str = "scene"  # scene (distractors, probes as set) | single: one object, one probe
    distractors: int = 2  # other objects in the camera view (0-3)
    confuser_prob: float = 0.9  # chance a distractor shows the touched block's other appearance
    probes: int = 2  # v3: probes pressing objects in multi-probe scenes (the touch is one's)
    single_probe_prob: float = 0.7  # v3: share of scenes with one probe (set on val, README)
    jitter: float = 0.25  # v3: within-class variability (tint, stripe/grating frequency, rotation)
    nuisance: float = 1.0  # sim: scale of the per-sample nuisances (viewpoint, light, sensor, ...)
    urdf_share: float = 0.25  # sim: share of objects that are pybullet_data random_urdfs meshes
    feel_strength: float = 1.0  # sim: scale of the felt micro-geometry's height (1: today's)
    cache: str | None = None  # sim: chunk cache root; chunks in ROOT/<hash of the settings>
    workers: int = 1  # sim: processes rendering missing chunks
    noise: float = 0.03  # pixel noise std (0..1 scale)
    label_noise: float = 0.1  # grasp label flip probability
    seed: int = 0


@dataclass
class ModelConfig:
    """Stage-2 model: the registered preset plus the ablation axes; ``None`` keeps the preset's value."""

    name: str = "convitac_tiny"  # a name from `convitac list models`
    fusion: str = "concat"  # add | concat | sws
    conditioning: str = "both"  # none | vision | touch | both (none: the network without CEC)
    conditioning_source: str = (
        "stage1"  # stage1 | random_frozen | learned: where CEC's queries come from
    )
    cec_tokens: str = "patch"  # patch | pooled (the reference release's length-one attention)
    cec_residual: bool = False  # add the query to the attention output (the reference's form)
    cec_shared_proj: bool = True  # one query projection for both modalities (false: one each)
    cec_frames: int | None = None  # E^c on the last k frames of each modality only (null: all)
    cec_image_size: int | None = None  # E^c on frames resized to this side (null: data's size)
    cec_pool_residual: bool = (
        False  # remedy: the fusion's pooled per-modality features beside CEC's
    )
    cec_attend: str = "joint"  # joint (Eq. 6) | per_modality: one softmax over each modality's keys
    token_grid: int | None = None  # sqrt(P): patch tokens per side after pooling (preset: 4)
    embed_dim: int | None = None  # ViT width per modality (preset default when null)
    depth: int | None = None  # ViT blocks per modality (preset default when null)
    drop_rate: float | None = None  # dropout before the classifier (preset default when null)
    vision_weights: str | None = None  # local file for the vision encoder (timm/DINO ViT, ResNet)
    touch_weights: str | None = None  # local file for the touch encoder; nothing is downloaded
    touch_format: str = "auto"  # auto | sparsh | t3 | tvl | timm: the touch_weights file's layout
    freeze_touch: bool = False  # keep the touch encoder frozen (the foundation encoders' protocol)
    touch_offset: int = 5  # Sparsh: frame t is stacked with frame t - offset (the window's first)
    kwargs: dict[str, Any] = field(default_factory=dict)  # more factory arguments, e.g. baselines'


@dataclass
class ContrastiveConfig:
    """Stage 1: the SimCLR-trained contrastive encoder E^c."""

    encoder: str = "vit_tiny"  # a name from `convitac list encoders`
    towers: str = "shared"  # shared: one E^c for both modalities (the paper) | separate: one each
    weights: str | None = None  # local timm checkpoint to start from; nothing is downloaded
    temperature: float = 0.1
    intra_modal: bool = False  # add augmented same-modality views as extra positives
    augment: bool = True  # batched SimCLR augmentation
    frame: str = "random"  # random | middle: the frame of each sequence a pair takes (val alike)
    transductive: bool = (
        False  # also pretrain on the val and test pairs (labels unread), as run.json records
    )
    unlabelled: str | None = None  # a folder or LeRobot dataset root: extra pairs (labels unread)
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_epochs: float = 1.0
    dino_epochs: int = 0  # DINO self-distillation of the backbone before SimCLR (0: none)
    dino_out_dim: int = 1024  # DINO head output (prototypes)
    dino_momentum: float = 0.996  # teacher EMA, raised to 1 on a cosine over the DINO epochs


@dataclass
class TrainConfig:
    """Stage 2 optimisation."""

    optimizer: str = "adamw"  # adamw | adam | sgd
    lr: float = 1e-3
    weight_decay: float = 0.05
    momentum: float = 0.9  # sgd only
    epochs: int = 15  # the schedule: every epoch runs unless train.patience is set
    patience: int | None = (
        None  # opt-in early stopping: epochs without a better val, after min_epochs
    )
    min_epochs: int = 0  # with train.patience: never stop before this many epochs
    label_fraction: float = 1.0  # share of the training objects whose labels Stage 2 uses
    batch_size: int = 64
    warmup_epochs: float = 1.0
    schedule: str = "cosine"  # cosine | constant
    grad_clip: float | None = 1.0
    label_smoothing: float = 0.0
    augment: bool = False  # light batched augmentation (brightness / contrast) in stage 2
    augment_strength: float = 0.15  # with train.augment: the jitter's relative amplitude
    cache_contrastive: bool = True  # precompute frozen E^c tokens once when not augmenting
    modality_dropout: float = 0.0  # remedy: share of samples with one modality's tokens masked
    aux_heads: float = 0.0  # remedy: loss weight of a unimodal head per encoder (0: none)
    ogm_alpha: float = 0.0  # remedy: OGM-GE's modulation strength (0: off; needs train.aux_heads)
    ogm_noise: bool = True  # with train.ogm_alpha: OGM-GE's Gaussian noise on the modulated grads


@dataclass
class ProbeConfig:
    """The frozen linear probe of a self-supervised baseline (``convitac probe``)."""

    preset: str = (
        "mvitac"  # mvitac (concat, Adam 1e-3, 100 epochs) | touch_and_go (touch, SGD 1.0, 60)
    )
    features: str | None = None  # concat | touch | vision (null: the preset's)
    epochs: int | None = None  # null: the preset's
    lr: float | None = None  # null: the preset's
    batch_size: int = 256
    trunk: str = "pretrained"  # pretrained | random: the control, the same probe on a random trunk


@dataclass
class RunConfig:
    """Where and how a run executes."""

    out_dir: str = "runs"
    name: str | None = None  # run directory name; default: <command>-<timestamp>
    seed: int = 0
    accelerator: str = "auto"  # auto | cpu | cuda | mps
    devices: str = "1"  # count, list or "auto"
    num_nodes: int = 1
    strategy: str = (
        "auto"  # auto | ddp (fsdp and ddp_spawn are refused: docs, "Running on a cluster")
    )
    sync_batchnorm: bool = False  # DDP: BatchNorm statistics over every rank's batch (GPU only)
    precision: str = "auto"  # auto | 32-true | bf16-mixed | 16-mixed
    attention: str = "auto"  # auto | sdpa | math: attention kernel (auto: per device, dtype, phase)
    compile: bool = False  # torch.compile the model in place (README: measured, off by default)
    progress: bool = True
    threads: int | None = (
        None  # torch CPU threads (null: OMP_NUM_THREADS, else this process's cores)
    )
    log_every: int = 20  # steps between metrics.jsonl rows
    ckpt_every: int = 0  # also checkpoint every N steps (0: only at epoch ends)
    resume: str | None = None  # "last" or a checkpoint path
    overwrite: bool = False  # replace a previous run of the same name (else: an error)


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    contrastive: ContrastiveConfig = field(default_factory=ContrastiveConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)  # once per class: --help builds ~15 parsers from them


def _is_optional(tp: Any) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert ``value`` (from YAML or the command line) to the declared type ``tp``."""
    optional, inner = _is_optional(tp)
    if isinstance(value, str) and inner is not str:
        value = yaml.safe_load(value) if value.strip() else None
    if value is None or (optional and isinstance(value, str) and value.lower() in ("none", "null")):
        if optional:
            return None
        raise UserError(f"{key}: expected {getattr(inner, '__name__', inner)}, got null")
    if inner is bool:
        if isinstance(value, bool):
            return value
        raise UserError(f"{key}: expected true or false, got {value!r}")
    if inner is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise UserError(f"{key}: expected an integer, got {value!r}")
    if inner is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise UserError(f"{key}: expected a number, got {value!r}")
    if typing.get_origin(inner) is dict or inner is dict:
        if isinstance(value, dict):
            return {str(k): v for k, v in value.items()}
        raise UserError(f"{key}: expected a mapping such as '{{name: value}}', got {value!r}")
    if inner is str:
        if isinstance(value, (dict, list)):
            raise UserError(f"{key}: expected a string, got {value!r}")
        return str(value)
    raise TypeError(f"{key}: unsupported config type {tp!r}")  # internal: a new field type


def _update_section(section: Any, values: dict[str, Any], prefix: str) -> None:
    hints = _field_types(type(section))  # type: ignore[arg-type]
    for key, value in values.items():
        if key not in hints:
            raise UserError(
                f"unknown config key '{prefix}{key}'; valid keys in {prefix.rstrip('.') or 'config'}: "
                f"{', '.join(sorted(hints))}"
            )
        setattr(section, key, coerce(value, hints[key], prefix + key))


def update(cfg: Config, values: dict[str, Any], source: str = "config") -> Config:
    """Apply a nested dict (e.g. a parsed YAML preset) to ``cfg`` in place."""
    sections = {f.name for f in dataclasses.fields(cfg)}
    if not isinstance(values, dict):
        raise UserError(f"{source}: expected a mapping of sections, got {type(values).__name__}")
    for name, sub in values.items():
        if name not in sections:
            raise UserError(
                f"{source}: unknown config section {name!r}; valid sections: {', '.join(sorted(sections))}"
            )
        if not isinstance(sub, dict):
            raise UserError(f"{source}: section {name!r} must be a mapping, got {sub!r}")
        _update_section(getattr(cfg, name), sub, f"{name}.")
    return cfg


def override(cfg: Config, dotted: str, value: Any) -> Config:
    """Apply one ``section.key=value`` override, e.g. ``override(cfg, "model.fusion", "sws")``."""
    parts = dotted.split(".")
    sections = {f.name for f in dataclasses.fields(cfg)}
    if len(parts) != 2 or parts[0] not in sections:
        raise UserError(
            f"unknown config key {dotted!r}; keys are <section>.<key> with section one of "
            f"{', '.join(sorted(sections))}"
        )
    _update_section(getattr(cfg, parts[0]), {parts[1]: value}, parts[0] + ".")
    return cfg


def preset_names() -> list[str]:
    return sorted(
        p.name[:-5]
        for p in resources.files("convitac.configs").iterdir()
        if p.name.endswith(".yaml")
    )


@functools.lru_cache(maxsize=64)
def _parsed(text: str) -> Any:
    # a preset is read for every config built (every cell of a study, every CLI parser): parsed
    # once per text, with libyaml where PyYAML has it; callers get a copy they may change
    return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def load_preset(name_or_path: str) -> dict[str, Any]:
    """Read a shipped preset by name (``demo``) or any YAML file by path."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        text, source = read_text(path), str(path)
    elif name_or_path in preset_names():
        text = resources.files("convitac.configs").joinpath(f"{name_or_path}.yaml").read_text()
        source = f"preset {name_or_path}"
    else:
        raise MissingFileError(
            f"config {name_or_path!r} is neither a YAML file nor a shipped preset "
            f"({', '.join(preset_names())})"
        )
    try:
        data = copy.deepcopy(_parsed(text)) or {}
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise UserError(
            f"{source}: not valid YAML at{where}: {getattr(e, 'problem', None) or e}"
        ) from None
    if not isinstance(data, dict):
        raise UserError(f"{source}: expected a mapping of sections at the top level")
    data.pop("description", None)
    return data


def build_config(preset: str | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Defaults, then a preset, then dotted overrides."""
    cfg = Config()
    if preset:
        update(cfg, load_preset(preset), source=preset)
    for key, value in (overrides or {}).items():
        override(cfg, key, value)
    return cfg


def config_from_dict(values: dict[str, Any]) -> Config:
    return update(Config(), values, source="saved config")


# What each value may be, checked by :func:`validate` before anything runs or is written.
# Numbers: (low, high, closed-low, closed-high); None is allowed for optional fields.
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "data.image_size": (8, math.inf, True, True),
    "data.vision_frames": (1, math.inf, True, True),
    "data.touch_frames": (1, math.inf, True, True),
    "data.frame_stride": (1, math.inf, True, True),
    "data.window_stride": (1, math.inf, True, True),
    "data.test_fraction": (0, 1, True, False),
    "data.val_fraction": (0, 1, True, False),
    "data.num_workers": (0, math.inf, True, True),
    "synthetic.num_samples": (1, math.inf, True, True),
    "synthetic.num_objects": (1, math.inf, True, True),
    "synthetic.confuser_prob": (0, 1, True, True),
    "synthetic.noise": (0, 1, True, True),
    "synthetic.label_noise": (0, 0.5, True, True),
    "synthetic.probes": (1, 3, True, True),
    "synthetic.single_probe_prob": (0, 1, True, True),
    "synthetic.jitter": (0, 3, True, True),
    "synthetic.nuisance": (0, 2, True, True),
    "synthetic.urdf_share": (0, 1, True, True),
    "synthetic.feel_strength": (0, 10, False, True),
    "synthetic.workers": (1, math.inf, True, True),
    "model.cec_frames": (1, math.inf, True, True),
    "model.cec_image_size": (8, math.inf, True, True),
    "model.token_grid": (1, math.inf, True, True),
    "model.embed_dim": (1, math.inf, True, True),
    "model.depth": (1, math.inf, True, True),
    "model.drop_rate": (0, 1, True, False),
    "contrastive.temperature": (0, math.inf, False, True),
    "contrastive.epochs": (0, math.inf, True, True),
    "contrastive.batch_size": (2, math.inf, True, True),
    "contrastive.lr": (0, math.inf, False, True),
    "contrastive.weight_decay": (0, math.inf, True, True),
    "contrastive.warmup_epochs": (0, math.inf, True, True),
    "contrastive.dino_epochs": (0, math.inf, True, True),
    "contrastive.dino_out_dim": (1, math.inf, True, True),
    "contrastive.dino_momentum": (0, 1, True, True),
    "train.lr": (0, math.inf, False, True),
    "train.weight_decay": (0, math.inf, True, True),
    "train.momentum": (0, 1, True, False),
    "train.epochs": (0, math.inf, True, True),
    "train.batch_size": (1, math.inf, True, True),
    "train.patience": (1, math.inf, True, True),
    "train.min_epochs": (0, math.inf, True, True),
    "train.label_fraction": (0, 1, False, True),
    "train.warmup_epochs": (0, math.inf, True, True),
    "train.grad_clip": (0, math.inf, False, True),
    "train.label_smoothing": (0, 1, True, False),
    "train.augment_strength": (0, 1, True, True),
    "train.modality_dropout": (0, 1, True, False),
    "train.aux_heads": (0, math.inf, True, False),
    "train.ogm_alpha": (0, math.inf, True, False),
    "probe.epochs": (1, math.inf, True, True),
    "probe.lr": (0, math.inf, False, True),
    "probe.batch_size": (1, math.inf, True, True),
    "run.num_nodes": (1, math.inf, True, True),
    "run.seed": (0, 2**32 - 1, True, True),  # numpy's and Fabric's seeds are unsigned 32-bit
    "data.split_seed": (0, 2**32 - 1, True, True),
    "synthetic.seed": (0, 2**32 - 1, True, True),
    "model.touch_offset": (0, math.inf, True, True),
    "run.threads": (1, math.inf, True, True),
    "run.log_every": (1, math.inf, True, True),
    "run.ckpt_every": (0, math.inf, True, True),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "data.task": TASKS,
    "synthetic.world": ("procedural", "sim"),
    "synthetic.shared": ("none", "block", "most", "all"),
    "synthetic.contact": ("scene", "single"),
    "contrastive.frame": ("random", "middle"),
    "contrastive.towers": ("shared", "separate"),
    "data.normalize": ("imagenet", "dataset"),
    "model.conditioning": ("none", "vision", "touch", "both"),
    "model.conditioning_source": ("stage1", "random_frozen", "learned"),
    "model.cec_tokens": ("patch", "pooled"),
    "model.cec_attend": ("joint", "per_modality"),
    "model.touch_format": ("auto", "sparsh", "t3", "tvl", "timm"),
    "train.optimizer": ("adamw", "adam", "sgd"),
    "train.schedule": ("cosine", "constant"),
    "probe.preset": ("mvitac", "touch_and_go"),
    "probe.features": ("concat", "touch", "vision"),
    "probe.trunk": ("pretrained", "random"),
    "run.accelerator": ("auto", "cpu", "cuda", "gpu", "mps"),
    "run.strategy": ("auto", "ddp", "ddp_spawn", "fsdp"),
    "run.precision": (
        "auto", "32-true", "32", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true",
    ),
    "run.attention": ("auto", "sdpa", "math"),
}  # fmt: skip


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _describe(low: float, high: float, closed_low: bool, closed_high: bool) -> str:
    lo = f"{'>=' if closed_low else '>'} {_num(low)}"
    if math.isinf(high):
        return lo
    return f"in {'[' if closed_low else '('}{_num(low)}, {_num(high)}{']' if closed_high else ')'}"


def validate(cfg: Config) -> Config:
    """Check every value against :data:`RANGES` and :data:`CHOICES`; all problems in one error.

    Called before a command reads data or writes anything, so a bad value never leaves a run
    directory behind (or replaces one).
    """
    problems = []
    for key, _, value, _ in iter_fields(cfg):
        if value is None:
            continue
        if isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{key} must be a finite number, got {value!r}")
            continue
        if key in RANGES:
            low, high, cl, ch = RANGES[key]
            ok = (value >= low if cl else value > low) and (value <= high if ch else value < high)
            if not ok or (isinstance(value, float) and math.isnan(value)):
                problems.append(f"{key} must be {_describe(low, high, cl, ch)}, got {value!r}")
        if key == "synthetic.version" and value not in (2, 3):
            problems.append(f"synthetic.version must be 2 or 3, got {value!r}")
        if key in CHOICES and value not in CHOICES[key]:
            problems.append(f"{key} must be one of {', '.join(CHOICES[key])}; got {value!r}")
    size_problem = image_size_problem(cfg)
    if size_problem:
        problems.append(size_problem)
    devices = str(cfg.run.devices).strip()
    if devices != "auto" and not (
        (devices.isdigit() and int(devices) >= 1)
        or ("," in devices and all(x.strip().isdigit() for x in devices.split(",") if x.strip()))
    ):
        problems.append(
            f"run.devices must be auto, a count >= 1 or a list of device indices such as 0,1; "
            f"got {cfg.run.devices!r}"
        )
    if cfg.run.resume not in (None, "last") and not Path(str(cfg.run.resume)).is_file():
        problems.append(
            f"run.resume must be 'last' or a checkpoint file; {cfg.run.resume!r} is neither"
        )
    if cfg.train.ogm_alpha > 0 and cfg.train.aux_heads <= 0:
        problems.append(
            "train.ogm_alpha needs train.aux_heads > 0: OGM-GE compares the modalities' own "
            "predictions, which the auxiliary unimodal heads give"
        )
    if cfg.synthetic.world == "sim" and cfg.synthetic.version != 3:
        problems.append(
            f"synthetic.version {cfg.synthetic.version} applies to the procedural world only; "
            "the sim world has one version (leave synthetic.version at 3)"
        )
    if cfg.synthetic.world != "sim" and cfg.synthetic.feel_strength != 1.0:
        problems.append(
            f"synthetic.feel_strength {cfg.synthetic.feel_strength} applies to the sim world "
            "(--synthetic.world sim); the procedural world's feel has no such knob"
        )
    if cfg.train.min_epochs > cfg.train.epochs:
        problems.append(
            f"train.min_epochs ({cfg.train.min_epochs}) must be <= train.epochs "
            f"({cfg.train.epochs}): a run cannot train more epochs than its schedule has"
        )
    if problems:
        raise UserError("invalid configuration: " + "; ".join(problems))
    return cfg


def memory_bytes() -> int:
    """This machine's physical memory (0 where it cannot be read)."""
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return 0


def image_size_problem(cfg: Config) -> str | None:
    """``data.image_size`` too large for this machine: one training batch of input frames as
    float32 (and, for the synthetic world, its samples as uint8) must fit in memory; the message
    gives the largest side that does at this batch size (the model needs more than its inputs)."""
    mem = memory_bytes()
    s, frames = cfg.data.image_size, cfg.data.vision_frames + cfg.data.touch_frames
    if not mem or not isinstance(s, int) or s < 1 or frames < 1:
        return None
    per_pixel = cfg.train.batch_size * frames * 3 * 4  # bytes of one batch per pixel of a side^2
    if cfg.data.dataset == "synthetic":
        per_pixel = max(per_pixel, cfg.synthetic.num_samples * frames * 3)
    if per_pixel * s * s <= mem:
        return None
    largest = int(math.isqrt(mem // per_pixel))
    return (
        f"data.image_size {s}: {per_pixel * s * s / 2**30:.3g} GiB of input frames at batch "
        f"{cfg.train.batch_size} x {frames} frames"
        + (
            f" ({cfg.synthetic.num_samples} synthetic samples)"
            if cfg.data.dataset == "synthetic"
            else ""
        )
        + f", more than this machine's {mem / 2**30:.1f} GiB; the inputs alone fit up to "
        f"{largest} px here (the model needs more)"
    )


@functools.cache
def field_comments(cls: type) -> dict[str, str]:
    """The ``# comment`` after each field of a config dataclass, for ``--help`` (read once)."""
    import re
    import sys

    try:  # the class's block of its module's source (inspect.getsource tokenises: slow at start-up)
        text = Path(str(sys.modules[cls.__module__].__file__)).read_text()
    except (OSError, TypeError, KeyError):  # no source shipped: help without comments
        return {}
    start = text.find(f"\nclass {cls.__name__}")
    if start < 0:
        return {}
    end = text.find("\nclass ", start + 1)
    source = text[start : end if end > 0 else len(text)]
    out = {}
    for line in source.splitlines():
        m = re.match(r"\s+(\w+): [^=]+=.*?#\s*(.+)$", line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def iter_fields(cfg: Config) -> typing.Iterator[tuple[str, Any, Any, str]]:
    """Yield ``(dotted_key, type, default, comment)`` for every leaf; used to build ``--help``."""
    for sec in dataclasses.fields(cfg):
        section = getattr(cfg, sec.name)
        hints = _field_types(type(section))  # type: ignore[arg-type]
        notes = field_comments(type(section))  # type: ignore[arg-type]
        for f in dataclasses.fields(section):
            yield (
                f"{sec.name}.{f.name}",
                hints[f.name],
                getattr(section, f.name),
                notes.get(f.name, ""),
            )
