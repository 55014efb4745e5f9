"""Score saved Stage-1 encoders on their own val split again, with the current val score.

    python benchmarks/stage1_rescore.py runs/align-s1/all-vit2-12k-s* --csv rescored.csv

Each argument is a ``convitac pretrain`` run directory: its ``config.yaml`` rebuilds the data
(the same world, split and frame rule), its ``contrastive_encoder.safetensors`` is loaded, and
:func:`convitac.engine.pretrain.stage1_val_score` scores it with the permutation test and, on a
synthetic world, the world's ceiling. For runs scored before a change of the val score (e.g. a
two-tower encoder's retrieval, now on its projections). Prints one Markdown row per run.

``--image-size N`` scores the encoder on frames resized to N px first, as CEC feeds its frozen
E^c when ``model.cec_image_size`` is N (bilinear with antialiasing, the position table resampled):
the resolution shift of the cheap CEC, measured on Stage 1's own val score.

    python benchmarks/stage1_rescore.py runs/align-s1/most-vit2-12k-s* --image-size 32
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from convitac.config import config_from_dict
from convitac.data import create_dataset
from convitac.data.preprocess import from_config
from convitac.engine.checkpoint import load_encoder
from convitac.engine.pretrain import STAGE1_PERMUTATIONS, stage1_val_score, world_ceiling
from convitac.engine.saved import run_config
from convitac.models.cec import resize_frames

KEYS = ["val_nt_xent", "val_nt_xent_chance", "val_nt_xent_ceiling", "val_perm_p", "val_captured",
        "val_top1", "val_top1_captured", "val_label_top1", "val_label_chance",
        "val_label_top1_ceiling", "val_label_captured"]  # fmt: skip


class _Local:
    """The device placement ``stage1_val_score`` asks of Fabric, on this process's CPU."""

    def to_device(self, x):  # type: ignore[no-untyped-def]
        return x


def resized(encoder, size: int):  # type: ignore[no-untyped-def]
    """``encoder`` reading every frame resized to ``size`` px first (CEC's ``encode_frames``)."""
    tokens = encoder.forward_tokens

    def forward_tokens(x, modality="vision"):  # type: ignore[no-untyped-def]
        return tokens(resize_frames(x, size), modality)

    encoder.forward_tokens = forward_tokens
    return encoder


def rescore(run: Path, sizes: list[int | None]) -> list[dict[str, object]]:
    """One row per size of ``sizes`` (``None``: the frames as the data give them)."""
    cfg = config_from_dict(run_config(run))
    splits = create_dataset(cfg)
    pre = from_config(cfg.data, splits["train"])
    c = cfg.contrastive
    ceiling = world_ceiling(cfg, splits["val"])
    rows = []
    for size in sizes:
        encoder = load_encoder(run).eval()
        if size is not None:
            encoder = resized(encoder, size)
        score = stage1_val_score(
            encoder, splits["val"], pre, _Local(), c.temperature, c.batch_size, cfg.data.task,
            frame=c.frame, permutations=STAGE1_PERMUTATIONS, ceiling=ceiling,
        )  # fmt: skip
        shown = size or cfg.data.image_size
        rows.append({"run": run.name, "seed": cfg.run.seed, "image_size": shown,
                     **{k: score.get(k) for k in KEYS}})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--csv", type=Path, help="also write the rows here")
    ap.add_argument(
        "--image-size", type=int, nargs="+", default=[None],
        help="score on frames resized to each of these sizes (CEC's model.cec_image_size)",
    )  # fmt: skip
    args = ap.parse_args()
    rows = [row for r in args.runs for row in rescore(r, args.image_size)]
    print("| run | seed | image_size | " + " | ".join(KEYS) + " |")
    print("|---|---|---|" + "---|" * len(KEYS))
    for r in rows:
        cells = [f"{r[k]:.4f}" if isinstance(r[k], float) else str(r[k]) for k in KEYS]
        print(f"| {r['run']} | {r['seed']} | {r['image_size']} | " + " | ".join(cells) + " |")
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["run", "seed", "image_size", *KEYS])
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
