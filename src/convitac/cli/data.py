"""``convitac data synth | limits | show | prepare | verify``: make, look at, cache and check data."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from convitac.cli.options import Commands, positive_int, seed_int
from convitac.config import Config
from convitac.errors import MissingFileError, UserError


def cmd_data_synth(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import world_from_config
    from convitac.data.formats.folder import MANIFEST, clear_folder, write_folder

    if (Path(args.out) / MANIFEST).exists() and not args.overwrite:
        raise UserError(
            f"{Path(args.out) / MANIFEST} exists: refusing to overwrite a dataset (pass --overwrite, "
            "or choose another --out)"
        )

    if args.workers:
        cfg.synthetic.workers = args.workers
    world = world_from_config(cfg.data, cfg.synthetic)
    print(world.summary())
    ds = world.generate(cfg.synthetic.num_samples)
    splits = world.split_indices(ds)
    if args.overwrite:  # nothing of the old dataset stays beside the new one
        clear_folder(args.out)
    manifest = write_folder(ds, args.out, splits, {"material": list(world.materials.names)})
    counts = ", ".join(f"{k} {len(v)}" for k, v in splits.items())
    print(f"wrote {len(ds)} samples ({counts}) to {manifest}")
    if args.videos:
        from convitac.data.formats.folder import write_videos

        files = write_videos(ds, args.out, splits.get(args.video_split, splits[next(iter(splits))]))
        print(f"wrote {', '.join(str(f) for f in files)}")
    return 0


def cmd_data_limits(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import world_from_config

    world = world_from_config(cfg.data, cfg.synthetic)
    lim = world.limits(args.scenes, seed=args.seed)
    version = getattr(world, "version", 2)
    name = "the sim world" if cfg.synthetic.world == "sim" else f"world v{version}"
    print(
        f"Best achievable accuracy on held-out objects, {name} ({args.scenes} "
        f"Monte-Carlo scenes, {world.num_materials} materials, {world.distractors} distractors, "
        f"confuser_prob {world.confuser_prob}); +/- is three standard errors of each column:"
    )
    print("| task | vision only | touch only | both |\n|---|---|---|---|")
    for task, row in lim.items():
        cells = " | ".join(
            f"{row[m]:.4f} +/- {row[f'error_{m}']:.4f}" for m in ("vision", "touch", "both")
        )
        print(f"| {task} | {cells} |")
    if "grasp" in lim:
        print(
            "grasp: press depth and size binned into 8 levels (the best binned rule: a lower "
            f"bound of the optimum); label noise {world.label_noise} caps every column at "
            f"{1 - world.label_noise:.2f}"
        )
    alone = single_modality_solves(lim)
    if alone:
        print(
            "warning: one modality alone reaches the 'both' column on "
            + ", ".join(f"{task} ({m})" for task, m in alone)
            + f": at synthetic.shared {getattr(world, 'shared', 'block')} these tasks do not "
            "need the pair, so a fusion result on them says nothing about relating the two "
            "streams (a lower level keeps the labels cross-modal)"
        )
    print_alignment_limits(world, cfg, args.scenes, args.seed, args.val_size)
    return 0


def single_modality_solves(lim: dict[str, dict[str, float]]) -> list[tuple[str, str]]:
    """(task, modality) pairs whose one-modality limit is within three standard errors of the
    'both' column: tasks that no longer need the two streams together."""
    out = []
    for task, row in lim.items():
        for m in ("vision", "touch"):
            if row[m] >= row["both"] - 3 * max(row[f"error_{m}"], 1e-3):
                out.append((task, m))
    return out


def print_alignment_limits(
    world: Any, cfg: Config, scenes: int, seed: int, val_size: int | None
) -> None:
    """What Stage 1 can align on ``world``: the shared information and the val ceiling."""
    import torch

    from convitac.data.worlds.limits import stage1_ceiling

    info = world.shared_information(scenes, seed)
    print(
        f"Shared information (synthetic.shared {world.shared}, contact {cfg.synthetic.contact}): "
        f"the material holds {info['material_bits']:.2f} bits; its appearance class and its feel "
        f"class both determine {info['shared_bits']:.2f} bits; one camera frame and one tactile "
        f"frame share {info['pair_bits']:.3f} bits of it (Monte-Carlo, plug-in"
        + ("; less than the shared bits: the camera does not always say which object is felt)"
           if info["pair_bits"] < info["shared_bits"] - 0.02 else ")")
    )  # fmt: skip
    if val_size:
        material = torch.arange(val_size) % world.num_materials  # a balanced val set
        shared, where = world.factors.shared[material], f"a balanced val set of {val_size} pairs"
    else:
        shared, material = world.val_shared(cfg.synthetic.num_samples)
        where = (
            f"this config's val split ({len(shared)} pairs of {cfg.synthetic.num_samples} samples)"
        )
    if len(shared) < 2:
        print("Stage-1 ceiling: the val split has fewer than 2 pairs")
        return
    c = stage1_ceiling(shared, material)
    below = 1 - c["nt_xent"] / c["nt_xent_chance"]
    print(
        f"Stage-1 ceiling on {where}, for an encoder that captures all the shared material "
        f"content and nothing else: val NT-Xent {c['nt_xent']:.4f} (chance "
        f"{c['nt_xent_chance']:.4f}, {below:.1%} below it), instance top-1 {c['top1']:.4f} "
        f"(chance {c['top1_chance']:.4f}), same-material top-1 {c['label_top1']:.3f} (chance "
        f"{c['label_chance']:.3f}). It counts the material only: cues both frames show of the "
        "press itself (its depth, timing, place) are not counted, so an encoder may beat the "
        "instance top-1 by them; `pretrain` reports the share of this ceiling it captures."
    )


class _Splits:
    """The splits of a dataset one after another (train, val, test first), as one dataset."""

    def __init__(self, splits: dict[str, Any]) -> None:
        order = [s for s in ("train", "val", "test") if s in splits]
        self.parts = [splits[s] for s in order + sorted(set(splits) - set(order))]

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def __getitem__(self, i: int) -> Any:
        for part in self.parts:
            if i < len(part):
                return part[i]
            i -= len(part)
        raise IndexError(i)


def show_source(source: str | None, cfg: Config) -> str:
    """What ``data show SOURCE`` reads: a dataset name (``synthetic``, ``folder``, ``lerobot``,
    a real dataset; without SOURCE, ``--data.dataset``), else a directory (a LeRobot dataset
    where it holds ``meta/info.json``, else the folder format). Sets ``cfg.data`` to match."""
    from convitac.data import _ensure_real_datasets
    from convitac.registry import DATASETS

    _ensure_real_datasets()
    name = source if source is not None else cfg.data.dataset
    if name in DATASETS:
        cfg.data.dataset = name
        return name
    root = Path(name)
    if not root.is_dir():
        raise MissingFileError(
            f"data show {name}: no such directory, and not a dataset name "
            f"({', '.join(DATASETS.names())})"
        )
    if cfg.data.root and Path(cfg.data.root).resolve() != root.resolve():
        raise UserError(
            f"data show {name} --data.root {cfg.data.root}: two roots named; give one of them"
        )
    cfg.data.root = str(root)
    lerobot = (root / "meta" / "info.json").is_file()
    cfg.data.dataset = "lerobot" if lerobot else "folder"
    return "folder-dir" if not lerobot else "lerobot"


def cmd_data_show(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data import FolderDataset, create_dataset, world_from_config
    from convitac.data.tasks import declared_names
    from convitac.viz.contact_sheet import contact_sheet

    kind = show_source(args.source, cfg)
    names = None
    if kind == "synthetic":  # only the samples shown are drawn
        world = world_from_config(cfg.data, cfg.synthetic)
        ds: Any = world.generate(max(args.num, 1))
        names = world.materials.names
    elif kind == "folder-dir":  # the frames as stored, not resized
        ds = FolderDataset(cfg.data.root or "", image_size=None)
    else:  # any registered dataset, read as training reads it (--data.* as there)
        ds = _Splits(create_dataset(cfg))
        names = tuple(declared_names(cfg).get("material") or ()) or None
    path = contact_sheet(ds, args.out, num_samples=args.num, material_names=names)
    print(f"wrote {path}")
    return 0


def _apply_dataset_flags(
    args: argparse.Namespace, cfg: Config, allowed: tuple[str, ...] = ()
) -> None:
    if args.dataset:
        cfg.data.dataset = args.dataset
    if args.root:
        cfg.data.root = args.root
    from convitac.data.real import LOADERS

    names = sorted(LOADERS) + list(allowed)
    if cfg.data.dataset not in names:
        raise UserError(f"--dataset must be one of {names}, got {cfg.data.dataset!r}")
    if not cfg.data.root:
        raise UserError(f"--root is needed: the {cfg.data.dataset} directory")
    root = Path(cfg.data.root)
    if not root.exists():
        raise MissingFileError(f"--root {root} does not exist")
    if root.is_file() and not (cfg.data.dataset == "folder" and root.suffix == ".csv"):
        raise UserError(f"--root {root} is a file; expected the {cfg.data.dataset} directory")


def cmd_data_prepare(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data.real import prepare

    _apply_dataset_flags(args, cfg)
    out = prepare(cfg.data.dataset, cfg.data, args.out, progress=cfg.run.progress)
    print(f"cache ready: train with --data.dataset {cfg.data.dataset} --data.cache {out}")
    return 0


def cmd_data_verify(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.data.formats.index import format_problems
    from convitac.data.real import verify
    from convitac.data.verify import verify_folder

    _apply_dataset_flags(args, cfg, allowed=("folder",))
    if cfg.data.dataset == "folder":
        found = verify_folder(
            str(cfg.data.root),
            cfg.data.allow_duplicates,
            allow_outside_root=cfg.data.allow_outside_root,
        )
        return 1 if found else 0
    entries, problems = verify(cfg.data.dataset, cfg.data)
    if problems:
        print(format_problems(problems, cfg.data.dataset, cfg.data.root or ""))
        return 1
    print(f"{cfg.data.dataset} at {cfg.data.root}: OK, {len(entries)} samples, no problems")
    return 0


def register(cmds: Commands) -> None:
    data = cmds.sub.add_parser(
        "data",
        help="make, look at, prepare and verify datasets",
        formatter_class=cmds.fmt,
        allow_abbrev=False,
    )
    dsub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)
    p = cmds.add(
        "synth",
        "write the synthetic world in the folder format (manifest.csv + PNG)",
        cmd_data_synth,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--videos",
        action="store_true",
        help="also write one split as vision.mp4 + touch.mp4 with per-frame labels (frames.csv)",
    )
    p.add_argument("--video-split", default="test", help="the split the videos show")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already at --out")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes rendering the sim world's chunks (same as --synthetic.workers)",
    )
    p = cmds.add(
        "limits",
        "best achievable accuracy per task from vision only, touch only and both (synthetic world)",
        cmd_data_limits,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument("--scenes", type=positive_int, default=1_000_000, help="Monte-Carlo scene draws")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the Monte-Carlo draws")
    p.add_argument(
        "--val-size",
        type=positive_int,
        default=None,
        help="the Stage-1 ceiling for a balanced val set of this many pairs (default: the "
        "config's own val split)",
    )
    p = cmds.add(
        "show",
        "write a contact sheet PNG of samples",
        cmd_data_show,
        ("data", "synthetic"),
        None,
        dsub,
    )
    p.add_argument(
        "source",
        nargs="?",
        default=None,
        help="a dataset name (synthetic, folder, lerobot, touch_and_go, ...: its --data.root and "
        "--data.* as in training), or a directory: a LeRobot dataset (meta/info.json) or the "
        "folder format; None: --data.dataset",
    )
    p.add_argument("--out", default="sheet.png", help="PNG path")
    p.add_argument("--num", type=positive_int, default=8, help="number of samples (rows)")

    for name, help_text, handler in (
        (
            "prepare",
            "decode a real dataset once into a resized uint8 cache (resumable)",
            cmd_data_prepare,
        ),
        (
            "verify",
            "check a real dataset tree and list every problem (exit 1 if any)",
            cmd_data_verify,
        ),
    ):
        p = cmds.add(name, help_text, handler, ("data", "run"), None, dsub)
        p.add_argument(
            "--dataset",
            default=None,
            help="touch_and_go | objectfolder_real | feeling_of_success"
            + (" | folder (your own manifest.csv)" if name == "verify" else ""),
        )
        p.add_argument("--root", default=None, help="the dataset directory as downloaded")
        if name == "prepare":
            p.add_argument("--out", required=True, help="cache directory")
