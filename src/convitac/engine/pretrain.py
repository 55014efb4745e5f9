"""Stage 1: SimCLR pretraining of the shared contrastive encoder ``E^c`` (Eq. 3-4).

Each training sample gives one (vision frame, touch frame) pair taken at the same point of its
sequences; both are augmented independently on the device and encoded by the one shared encoder.
Only the training split is used, so held-out objects stay unseen in both stages.

With ``contrastive.dino_epochs > 0`` the backbone is first trained by DINO self-distillation on
the training frames of both modalities, or each tower of a two-tower E^c on its own modality's
frames (the paper's E^c starts from DINO weights; offline, this is how a DINO row differs from a
plain ViT row), then SimCLR continues from it.

For a self-supervised baseline (``--model.name vt_cmc|ssvtp|mvitac``) the same command pretrains
the baseline's two encoders with its own objective (:func:`pretrain_baseline`); its linear probe
is then ``convitac probe RUN``.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from convitac.config import Config, validate
from convitac.data import create_dataset
from convitac.data.preprocess import from_config
from convitac.data.transforms import simclr_augment
from convitac.engine.checkpoint import save_encoder
from convitac.engine.loop import (
    RunDir,
    fit,
    record_inputs,
    replacing,
    setup_fabric,
    setup_training,
    training_loader,
)
from convitac.errors import UserError
from convitac.losses.contrastive import DINOLoss
from convitac.losses.ntxent import NTXentLoss
from convitac.models import create_contrastive_encoder
from convitac.models.contrastive import tower_kwargs

ENCODER_FILE = "contrastive_encoder.safetensors"


FRAME_RULES = ("random", "middle")


def paired_frames(
    vision: torch.Tensor,
    touch: torch.Tensor,
    keep_first: bool = False,
    middle: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One frame per sample from each sequence, at the same relative time: a random one (from
    ``generator`` when given), or with ``middle`` the middle one of the vision sequence.

    (B, Nv, 3, H, W), (B, Nt, 3, H, W) -> (B, 3, H, W), (B, 3, H, W); with ``keep_first`` the
    touch frame comes with its sequence's first frame, (B, 2, 3, H, W) (for a background
    subtracted against it: :class:`~convitac.data.preprocess.Preprocess` reads frame 0).
    """
    b, nv, nt = vision.shape[0], vision.shape[1], touch.shape[1]
    if middle:
        jv = torch.full((b,), nv // 2, dtype=torch.long)
    else:
        jv = torch.randint(nv, (b,), generator=generator)
    jt = (jv * nt) // nv
    rows = torch.arange(b)
    if keep_first:
        return vision[rows, jv], torch.stack([touch[:, 0], touch[rows, jt]], 1)
    return vision[rows, jv], touch[rows, jt]


def unit_pair(
    pre: Any,
    fabric: Any,
    batch: dict[str, Any],
    middle: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`paired_frames` of a batch on the device, as [0, 1] floats through ``pre``'s
    :meth:`~convitac.data.preprocess.Preprocess.unit` (the touch frame background-subtracted
    against its sequence's first frame when ``data.background`` is ``first``)."""
    v, t = paired_frames(
        batch["vision"], batch["touch"], pre.background == "first", middle, generator
    )
    v = pre.unit(fabric.to_device(v), "vision")
    t = pre.unit(fabric.to_device(t), "touch")
    return v, (t[:, -1] if t.ndim == 5 else t)


# Stage 1 "did not train": its val pairs are not told apart from shuffled pairings. The test
# permutes which touch frame goes with which camera frame (the encoder fixed) STAGE1_PERMUTATIONS
# times; p is the share of pairings scoring at least as well as the true one (counting the true
# one), and p > STAGE1_ALPHA marks the encoder. No fixed share of chance: on a world whose
# camera and touch share one bit even a perfect encoder sits within 10 % of chance.
STAGE1_PERMUTATIONS = 999
STAGE1_ALPHA = 0.01


def stage1_not_trained(perm_p: object) -> bool:
    """Whether a Stage 1's val alignment is indistinguishable from shuffled pairings
    (``perm_p > STAGE1_ALPHA``; ``False`` when unknown)."""
    if perm_p in (None, ""):
        return False
    return float(perm_p) > STAGE1_ALPHA  # type: ignore[arg-type]


def permutation_p(
    zv: torch.Tensor, zt: torch.Tensor, permutations: int = STAGE1_PERMUTATIONS, seed: int = 0
) -> float:
    """p of the pairing of ``zv`` (N, D) with ``zt`` (N, D) against shuffled pairings.

    Under NT-Xent over the N pairs at once, a pairing's loss differs from another's only through
    the sum of its cross-modal cosine similarities (every denominator holds all other frames,
    whatever the pairing), so the statistic is the mean paired similarity: p is the share of
    ``permutations`` random pairings (plus the true one) whose mean is at least the true one's.
    """
    zv = torch.nn.functional.normalize(zv.float(), dim=1)
    zt = torch.nn.functional.normalize(zt.float(), dim=1)
    sim = zv @ zt.T
    n = len(sim)
    observed = float(sim.diagonal().mean())
    g = torch.Generator().manual_seed(seed)
    rows, hits, left = torch.arange(n).view(1, n), 0, permutations
    while left > 0:
        k = min(left, 128)
        perm = torch.argsort(torch.rand(k, n, generator=g), 1).to(sim.device)
        hits += int((sim[rows.to(sim.device), perm].mean(1) >= observed - 1e-7).sum())
        left -= k
    return (1 + hits) / (1 + permutations)


def _retrieval_top1(a: torch.Tensor, b: torch.Tensor, labels: torch.Tensor | None = None) -> float:
    """Cross-modal nearest-neighbour retrieval by cosine similarity, both directions averaged:
    the share of rows whose nearest row of the other modality is their own pair or, with
    ``labels``, has their label."""
    sim = torch.nn.functional.normalize(a, dim=1) @ torch.nn.functional.normalize(b, dim=1).T
    target = labels if labels is not None else torch.arange(len(a), device=sim.device)
    found = (sim.argmax(1), sim.argmax(0))
    if labels is not None:
        found = (labels[found[0]], labels[found[1]])
    return 0.5 * sum(float((f == target).float().mean()) for f in found)


@torch.no_grad()
def stage1_val_score(
    encoder: Any,
    dataset: Any,
    pre: Any,
    fabric: Any,
    temperature: float,
    batch_size: int,
    task: str | None = None,
    frame: str = "middle",
    permutations: int = 0,
    ceiling: dict[str, float] | None = None,
) -> dict[str, float]:
    """E^c's cross-modal alignment on held-out pairs, without augmentation, in ``eval()`` (as
    CEC uses it): every val sample's vision frame and its touch frame at the same time, chosen by
    Stage 1's own frame rule ``frame`` (``middle``, or ``random``: drawn once from a fixed seed,
    the same pairs every epoch), so val scores what training optimises and no more.

    - ``val_nt_xent``: NT-Xent over the whole val set at once, with ``val_nt_xent_chance`` =
      ``ln(2N - 1)``, what an encoder with no alignment scores (the projector normalises each
      modality over the val set, as training does over its batch);
    - ``val_top1``: cross-modal retrieval from the mean-pooled backbone tokens (what the fusion's
      queries are made of), each modality standardised over the val set (its own offset and
      scale removed, as the projector's BatchNorm and the attention's projections can), cosine
      similarity: the share of samples whose paired frame of the other modality is the nearest,
      both directions averaged; chance ``val_top1_chance`` = 1 / N (a two-tower E^c's towers
      give tokens in two spaces: its retrieval is scored on the projections, the one space);
    - with ``task`` (a task the val samples are labelled for): ``val_label_top1``, the same
      retrieval counted as found when the nearest frame has the sample's label (over the
      labelled samples), chance ``val_label_chance`` = the sum of squared class shares. The
      labels only read the result; Stage 1 never trains on them;
    - with ``permutations``: ``val_perm_p``, :func:`permutation_p` of the projections (the
      "not trained" mark, :func:`stage1_not_trained`);
    - with ``ceiling`` (:func:`~convitac.data.worlds.limits.stage1_ceiling` of the val pairs'
      shared classes, on a world): ``val_nt_xent_ceiling``, ``val_top1_ceiling``,
      ``val_label_top1_ceiling`` and the shares of the way from chance to them captured,
      ``val_captured`` (NT-Xent), ``val_top1_captured`` and ``val_label_captured``.

    Pure of the training state: the encoder's mode and buffers are kept and the global RNG is
    untouched.
    """
    from convitac.data.loader import BatchLoader

    raw = encoder.module if hasattr(encoder, "module") else encoder
    was_training = raw.training
    raw.eval()
    pooled: dict[str, list[torch.Tensor]] = {"v": [], "t": []}
    labels: list[torch.Tensor] = []
    if frame not in FRAME_RULES:
        raise UserError(f"contrastive.frame must be one of {FRAME_RULES}, got {frame!r}")
    g = torch.Generator().manual_seed(0)
    for batch in BatchLoader(dataset, batch_size):
        v, t = unit_pair(pre, fabric, batch, middle=frame == "middle", generator=g)
        for key, x, modality in (("v", v, "vision"), ("t", t, "touch")):
            pooled[key].append(raw.forward_tokens(pre.norm(x, modality), modality).mean(1))
        if task is not None and task in batch.get("labels", {}):
            labels.append(torch.as_tensor(batch["labels"][task]))
    raw.train(was_training)
    f = {k: torch.cat(v) for k, v in pooled.items()}
    # The projector sees each modality as one batch, as in training (one pass per modality, so
    # its BatchNorm normalises each with its own statistics; in eval() mode the running averages
    # mix both and bring back the vision/touch offset). A copy, so no running statistic moves.
    heads = {"v": raw.projector, "t": getattr(raw, "touch_projector", None) or raw.projector}
    z = {k: copy.deepcopy(heads[k]).train()(x).float() for k, x in f.items()}
    n = f["v"].shape[0]
    # Retrieval compares a camera frame with the touch frames in one space: a shared E^c's pooled
    # tokens (what CEC reads); a two-tower E^c's towers put their tokens in two spaces, and only
    # the projections are trained into one, so it is scored there.
    space = z if getattr(raw, "touch_backbone", None) is not None else f
    std = {
        k: (x.float() - x.float().mean(0)) / x.float().std(0).clamp_min(1e-6)
        for k, x in space.items()
    }
    out = {
        "val_nt_xent": float(NTXentLoss(temperature)(z["v"], z["t"])),
        "val_nt_xent_chance": math.log(max(2 * n - 1, 1)),
        "val_top1": _retrieval_top1(std["v"], std["t"]),
        "val_top1_chance": 1.0 / n,
    }
    y = torch.cat(labels).to(std["v"].device) if labels else None
    if y is not None and len(y) == n and int((y >= 0).sum()) >= 2:
        keep = y >= 0
        # float64 as the ceiling is, on the CPU (MPS has no float64)
        share = torch.bincount(y[keep].cpu()).double() / int(keep.sum())
        out["val_label_top1"] = _retrieval_top1(std["v"][keep], std["t"][keep], y[keep])
        out["val_label_chance"] = float((share**2).sum())
    if permutations > 0 and n >= 2:
        out["val_perm_p"] = permutation_p(z["v"], z["t"], permutations)
    from convitac.data.worlds.limits import captured, shares_nothing

    if ceiling:
        out["val_nt_xent_ceiling"] = ceiling["nt_xent"]
    # where camera and touch share nothing every ceiling is chance and no share of it can be
    # captured (the label one was the quotient of two rounding errors, e.g. 1.7e6)
    if ceiling and not shares_nothing(out["val_nt_xent_chance"], ceiling["nt_xent"]):
        out["val_top1_ceiling"] = ceiling["top1"]
        pairs = [
            ("val_captured", "val_nt_xent", "val_nt_xent_chance", "nt_xent"),
            ("val_top1_captured", "val_top1", "val_top1_chance", "top1"),
        ]
        if "label_top1" in ceiling and "val_label_top1" in out:
            out["val_label_top1_ceiling"] = ceiling["label_top1"]
            pairs.append(("val_label_captured", "val_label_top1", "val_label_chance", "label_top1"))
        for name, key, chance, ref in pairs:
            got = captured(float(out[key]), float(out[chance]), ceiling[ref])
            if got is not None:
                out[name] = got
    return out


# What pretrain() returns of the val score beyond the loss, top-1s and the mark.
STAGE1_EXTRA = (
    "val_perm_p",
    "val_nt_xent_ceiling",
    "val_captured",
    "val_top1_captured",
    "val_label_captured",
)


class Pairs:
    """Several datasets' samples as one, for Stage 1 (which reads their frames, never labels):
    the labelled training split, then the val and test splits under ``contrastive.transductive``,
    then ``contrastive.unlabelled``'s pairs."""

    def __init__(self, parts: list[tuple[str, Any]]) -> None:
        self.names = [n for n, p in parts if len(p)]
        self.parts = [p for _, p in parts if len(p)]
        self.starts = np.cumsum([0] + [len(p) for p in self.parts])
        shapes = {n: (tuple(p[0]["vision"].shape), tuple(p[0]["touch"].shape))
                  for n, p in zip(self.names, self.parts, strict=True)}  # fmt: skip
        if len(set(shapes.values())) > 1:
            raise UserError(
                "Stage 1's pairs must share one frame shape; got "
                + ", ".join(f"{n}: vision {v} touch {t}" for n, (v, t) in shapes.items())
                + " (set data.image_size, data.vision_frames and data.touch_frames for both)"
            )

    def __len__(self) -> int:
        return int(self.starts[-1])

    def _where(self, i: int) -> tuple[Any, int]:
        k = int(np.searchsorted(self.starts, i, side="right")) - 1
        return self.parts[k], int(i - self.starts[k])

    def __getitem__(self, i: int) -> Any:
        part, j = self._where(int(i))
        return part[j]

    def get_batch(self, idx: np.ndarray) -> dict[str, Any]:
        idx = np.asarray(idx, dtype=np.int64)
        vision: list[torch.Tensor] = [torch.empty(0)] * len(idx)
        touch: list[torch.Tensor] = [torch.empty(0)] * len(idx)
        for k, part in enumerate(self.parts):
            mine = np.nonzero((idx >= self.starts[k]) & (idx < self.starts[k + 1]))[0]
            if not len(mine):
                continue
            local = idx[mine] - self.starts[k]
            if hasattr(part, "get_batch"):
                b = part.get_batch(local)
                v, t = b["vision"], b["touch"]
            else:
                items = [part[int(j)] for j in local]
                v = torch.stack([x["vision"] for x in items])
                t = torch.stack([x["touch"] for x in items])
            for n, pos in enumerate(mine):
                vision[pos], touch[pos] = v[n], t[n]
        return {"vision": torch.stack(vision), "touch": torch.stack(touch), "labels": {},
                "meta": {}, "index": torch.from_numpy(idx)}  # fmt: skip

    @property
    def object_ids(self) -> list[Any]:
        return [f"{n}:{o}" for n, p in zip(self.names, self.parts, strict=True)
                for o in getattr(p, "object_ids", range(len(p)))]  # fmt: skip


def unlabelled_pairs(cfg: Config, root: str) -> Any:
    """Every sample of the folder or LeRobot dataset at ``root`` (all its splits), read with this
    run's frame settings; its labels are never read."""
    from convitac.data import create_dataset

    path = Path(root).expanduser()
    if not path.is_dir():
        raise UserError(f"contrastive.unlabelled {root}: no such directory")
    other = copy.deepcopy(cfg)
    other.data.dataset = "lerobot" if (path / "meta" / "info.json").is_file() else "folder"
    other.data.root = str(path)
    other.data.normalize = "imagenet"  # its statistics are not this run's: nothing is fitted on it
    splits = create_dataset(other)
    return Pairs([(f"unlabelled {s}", d) for s, d in splits.items()])


def stage1_pairs(cfg: Config, splits: dict[str, Any], say: Any = print) -> Any:
    """The pairs Stage 1 trains on: the training split, and with ``contrastive.transductive`` the
    val and test pairs too (the paper's "SimCLR on all visual-tactile data": its val score is then
    on pairs it trained on), and ``contrastive.unlabelled``'s."""
    c = cfg.contrastive
    parts: list[tuple[str, Any]] = [("train", splits["train"])]
    if c.transductive:
        parts += [(s, splits[s]) for s in ("val", "test") if s in splits]
    if c.unlabelled:
        parts.append(("unlabelled", unlabelled_pairs(cfg, c.unlabelled)))
    if len(parts) == 1:
        return splits["train"]
    pairs = Pairs(parts)
    say(
        f"stage 1 pairs: {len(pairs)} ("
        + ", ".join(f"{n} {len(p)}" for n, p in zip(pairs.names, pairs.parts, strict=True))
        + ")"
        + (
            "; transductive: it sees the val and test pairs (not their labels), so its val "
            "score is on pairs it trained on, and every cell that uses it says so"
            if c.transductive
            else ""
        )
    )
    return pairs


def stage1_verdict(summary: dict[str, Any], task: str | None) -> list[str]:
    """What a Stage 1's val score means for CEC, in a sentence or two (printed by ``pretrain``)."""
    p = summary.get("val_perm_p")
    if p is None:
        return []
    if stage1_not_trained(p):
        lines = [
            f"warning: stage 1 did not train: its val pairs are not told apart from shuffled "
            f"pairings (permutation p {p:.3f} > {STAGE1_ALPHA}), so CEC would condition on an "
            "encoder with no cross-modal alignment that holds on held-out objects"
        ]
    else:
        lines = [
            f"stage 1 aligns held-out pairs beyond shuffled pairings (permutation p {p:.3f} <= "
            f"{STAGE1_ALPHA}): CEC can condition on what the two modalities share"
        ]
    if "val_captured" in summary:
        label = (
            f", same-{task or 'label'} top-1 {summary['val_label_captured']:.0%}"
            if "val_label_captured" in summary
            else ""
        )
        lines.append(
            f"of this world's ceiling (an encoder of all the shared material content, `convitac "
            f"data limits`) it captures: NT-Xent {summary['val_captured']:.0%}, instance top-1 "
            f"{summary['val_top1_captured']:.0%}{label}"
        )
        if max(summary["val_captured"], summary["val_top1_captured"]) >= 1.005:  # > 100% printed
            lines.append(
                "above 100%: it also pairs frames on what both show of the one press (its depth, "
                f"place, timing), which the ceiling does not count; the same-{task or 'label'} "
                f"top-1 is the share that is about the {task or 'label'}"
                if "val_label_captured" in summary
                else "above 100%: it also pairs frames on what both show of the one press (its "
                "depth, place, timing), which the ceiling does not count"
            )
    elif summary.get("val_nt_xent_ceiling") is not None:
        lines.append(
            "this world's camera and touch share no material information: no ceiling"
            + (
                ", and the alignment above is on what both frames show of the press (its depth, "
                "place, timing), not on the material"
                if not stage1_not_trained(p)
                else ""
            )
        )
    else:
        lines.append(
            "no ceiling on this dataset (no generative factors): the permutation test and the "
            "retrieval top-1s above are the measure; CEC helps a task only as far as the task's "
            "information is in both modalities"
        )
    return lines


def world_ceiling(cfg: Config, dataset: Any) -> dict[str, float] | None:
    """:func:`~convitac.data.worlds.limits.stage1_ceiling` of ``dataset``'s pairs when they come
    from a synthetic world (``None`` for a user's dataset: no generative factors, no ceiling)."""
    if cfg.data.dataset != "synthetic" or dataset is None or len(dataset) < 2:
        return None
    from convitac.data import world_from_config
    from convitac.data.worlds.limits import stage1_ceiling

    try:
        shared_of = world_from_config(cfg.data, cfg.synthetic).shared_classes
        shared = shared_of(dataset.object_ids)
    except (AttributeError, ValueError):  # not the world's own samples (no objNNN ids)
        return None
    labels = dataset.labels.get(cfg.data.task) if hasattr(dataset, "labels") else None
    y = torch.as_tensor(labels) if labels is not None else None
    return stage1_ceiling(shared, y if y is not None and bool((y >= 0).all()) else None)


def _fit_stage1(
    cfg: Config,
    fabric: Any,
    model: Any,
    optimizer: Any,
    loader: Any,
    step: Any,
    run_dir: RunDir,
    on_epoch_end: Any = None,
) -> dict[str, Any]:
    """The ``contrastive`` section's schedule through the shared loop (E^c and the baselines)."""
    c = cfg.contrastive
    return fit(
        fabric,
        model,
        optimizer,
        loader,
        step,
        c.epochs,
        run_dir,
        stage="pretrain",
        warmup_epochs=c.warmup_epochs,
        grad_clip=cfg.train.grad_clip,
        log_every=cfg.run.log_every,
        ckpt_every=cfg.run.ckpt_every,
        progress=cfg.run.progress,
        resume=cfg.run.resume,
        on_epoch_end=on_epoch_end,
    )


def pretrain(cfg: Config, splits: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run Stage 1; returns ``{"run_dir", "encoder", "loss", "val_nt_xent",
    "val_nt_xent_chance", "val_top1", "val_label_top1", "not_trained"}``: the encoder's path on
    disk, the last epoch's training loss and val score (:func:`stage1_val_score`; ``None``
    without a val split) and :func:`stage1_not_trained` of it.

    For a self-supervised baseline this is :func:`pretrain_baseline` (``encoder`` is then its
    export directory).
    """
    from convitac.models.baselines import SSL_BASELINES, base_name

    validate(cfg)
    if base_name(cfg.model.name) in SSL_BASELINES:
        return pretrain_baseline(cfg, splits)
    if base_name(cfg.model.name):
        raise UserError(
            f"{cfg.model.name} is trained end to end: use `convitac train --model.name {cfg.model.name}`"
        )
    if cfg.contrastive.epochs < 1:
        raise UserError(
            f"contrastive.epochs must be >= 1, got {cfg.contrastive.epochs} (0 would save an "
            "untrained encoder)"
        )
    if cfg.contrastive.dino_epochs > 0 and cfg.run.resume:
        raise UserError(
            "resuming a Stage 1 with contrastive.dino_epochs > 0 is not supported: rerun it with "
            "--run.overwrite true"
        )
    fabric = setup_fabric(cfg.run)
    splits = splits if splits is not None else create_dataset(cfg)
    labelled = splits["train"]
    record_inputs(cfg, labelled[0], fabric.print)
    train = stage1_pairs(cfg, splits, fabric.print)
    c = cfg.contrastive
    size = int(train[0]["vision"].shape[-1])
    grid = {"token_grid": cfg.model.token_grid} if cfg.model.token_grid else {}  # E^c's 16 tokens
    encoder = create_contrastive_encoder(
        c.encoder, img_size=size, weights=c.weights, **grid, **tower_kwargs(c.towers)
    )
    run_dir = RunDir(cfg, "pretrain", fabric)  # after data and encoder are validated
    with replacing(run_dir):
        if fabric.is_global_zero:  # where E^c's initial weights came from (file + hash, or random)
            report = getattr(encoder.backbone, "weights_report", {"init": "random"})
            (run_dir.path / "weights.json").write_text(
                json.dumps({"contrastive": report}, indent=2)
            )
        if c.dino_epochs > 0:
            dino_pretrain(cfg, fabric, encoder, train, run_dir)
        loss_fn = NTXentLoss(c.temperature, gather_distributed=True)
        params = list(encoder.parameters())
        encoder, optimizer = setup_training(
            fabric, encoder, params, cfg.run, "adamw", c.lr, c.weight_decay
        )
        loader = training_loader(fabric, train, c.batch_size, cfg.run.seed, cfg.data.num_workers)

        pre = from_config(cfg.data, labelled)  # E^c sees what Stage 2 will give it

        def views(x: torch.Tensor, modality: str) -> torch.Tensor:
            return pre.norm(simclr_augment(x) if c.augment else x, modality)

        def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
            v, t = unit_pair(pre, fabric, batch, middle=c.frame == "middle")
            b = v.shape[0]
            if c.intra_modal:
                zv, zv2 = encoder(
                    torch.cat([views(v, "vision"), views(v, "vision")]), "vision"
                ).split(b)
                zt, zt2 = encoder(torch.cat([views(t, "touch"), views(t, "touch")]), "touch").split(
                    b
                )
                cross = loss_fn(zv, zt)
                intra = 0.5 * (loss_fn(zv, zv2) + loss_fn(zt, zt2))
                return cross + intra, {
                    "cross": float(cross.detach()),
                    "intra": float(intra.detach()),
                }
            # One pass per modality, so the projector's BatchNorm normalises each modality with its
            # own batch statistics; a joint pass leaves a constant vision/touch offset that stalled
            # learning on the synthetic world (see the README's notes on Stage 1).
            return loss_fn(
                encoder(views(v, "vision"), "vision"), encoder(views(t, "touch"), "touch")
            ), {}

        val = splits.get("val")
        ceiling = world_ceiling(cfg, val)

        def score(epoch: int) -> dict[str, float]:
            if val is None or len(val) < 2:
                return {}
            return stage1_val_score(
                encoder,
                val,
                pre,
                fabric,
                c.temperature,
                c.batch_size,
                cfg.data.task,
                frame=c.frame,
                permutations=STAGE1_PERMUTATIONS,
                ceiling=ceiling,
            )

        summary = _fit_stage1(cfg, fabric, encoder, optimizer, loader, step, run_dir, score)
        path = run_dir.path / ENCODER_FILE
        untrained = stage1_not_trained(summary.get("val_perm_p"))
        if fabric.is_global_zero:
            save_encoder(encoder.module if hasattr(encoder, "module") else encoder, path)
            on_val = (
                f", val NT-Xent {summary['val_nt_xent']:.4f} (chance {summary['val_nt_xent_chance']:.4f}), "
                f"val top-1 {summary['val_top1']:.3f} (chance {summary['val_top1_chance']:.3f})"
                + (
                    f", val same-{cfg.data.task} top-1 {summary['val_label_top1']:.3f} "
                    f"(chance {summary['val_label_chance']:.3f})"
                    if "val_label_top1" in summary
                    else ""
                )
                if "val_nt_xent" in summary
                else ""
            )
            fabric.print(
                f"stage 1 done: NT-Xent {summary.get('train_loss', float('nan')):.4f}{on_val}; "
                f"encoder written to {path}"
            )
            for line in stage1_verdict(summary, cfg.data.task):
                fabric.print(line)
        fabric.barrier()
        return {
            "run_dir": run_dir.path,
            "encoder": Path(path),
            "transductive": bool(c.transductive),
            "loss": summary.get("train_loss"),
            "val_nt_xent": summary.get("val_nt_xent"),
            "val_nt_xent_chance": summary.get("val_nt_xent_chance"),
            "val_top1": summary.get("val_top1"),
            "val_label_top1": summary.get("val_label_top1"),
            **{k: summary.get(k) for k in STAGE1_EXTRA},
            "not_trained": untrained,
        }


# --------------------------------------------------------------------------------------------
def pretrain_baseline(cfg: Config, splits: dict[str, Any] | None = None) -> dict[str, Any]:
    """Pretrain a self-supervised baseline's encoders with its own loss (``model.ssl_loss``).

    Reads the ``contrastive`` section for the schedule (epochs, batch size, lr, weight decay,
    warm-up). The views are each baseline's published family (random resized crop 0.2-1 and flip,
    plus grayscale p=0.2 for SSVTP and MViTac), part of the method and so on unless the model's
    own ``augment`` argument is false (``contrastive.augment`` is ConViTac's Stage-1 setting). Writes ``export/``
    (``model.safetensors`` + ``config.json``) for ``convitac probe``. Returns ``{"run_dir",
    "encoder": export dir, "loss"}``.
    """
    from convitac.engine.checkpoint import export_model
    from convitac.engine.train import model_kwargs, spec_kwargs, write_weights_report
    from convitac.models import create_model

    fabric = setup_fabric(cfg.run)
    splits = splits if splits is not None else create_dataset(cfg)
    record_inputs(cfg, splits["train"][0], fabric.print)
    train = stage1_pairs(cfg, splits, fabric.print)  # the SSL baselines take the same pairs
    c = cfg.contrastive
    kwargs = model_kwargs(cfg, 2, train[0])
    kwargs.update(pretraining=True, num_samples=len(train))
    model: Any = create_model(cfg.model.name, **kwargs)
    run_dir = RunDir(cfg, "pretrain", fabric)  # after data and model are validated
    with replacing(run_dir):
        write_weights_report(model, run_dir.path)
        gray = 0.0 if model.__class__.__name__ == "VTCMC" else 0.2
        trainable = [p for p in model.parameters() if p.requires_grad]
        model, optimizer = setup_training(
            fabric, model, trainable, cfg.run, "adamw", c.lr, c.weight_decay
        )
        raw: Any = model.module if hasattr(model, "module") else model
        loader = training_loader(fabric, train, c.batch_size, cfg.run.seed, cfg.data.num_workers)

        pre = from_config(
            cfg.data, train
        )  # the baseline's encoders see what fine-tuning gives them

        def view(x: torch.Tensor, modality: str) -> torch.Tensor:
            if not raw.augment:
                return pre.norm(x, modality)
            aug = simclr_augment(
                x, crop_scale=(0.2, 1.0), jitter_prob=0.0, gray_prob=gray, blur_prob=0.0
            )
            return pre.norm(aug, modality)

        def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
            v, t = unit_pair(pre, fabric, batch)
            index = fabric.to_device(torch.as_tensor(batch["index"]))
            return raw.ssl_loss(v, t, index, view)

        summary = _fit_stage1(cfg, fabric, model, optimizer, loader, step, run_dir)
        out = run_dir.path / "export"
        if fabric.is_global_zero:
            spec = {
                "name": cfg.model.name,
                "kwargs": spec_kwargs(kwargs),
                "task": None,
                "stage": "pretrain",
            }
            export_model(raw, spec, out)
            fabric.print(
                f"pretraining of {cfg.model.name} done: loss {summary.get('train_loss', float('nan')):.4f}; "
                f"encoders in {out} (next: convitac probe {run_dir.path})"
            )
        fabric.barrier()
        return {"run_dir": run_dir.path, "encoder": out, "loss": summary.get("train_loss")}


class _DINO(nn.Module):
    """Student backbone + head and an EMA teacher copy (DINO, Caron et al. 2021)."""

    def __init__(self, backbone: nn.Module, dim: int, out_dim: int) -> None:
        super().__init__()
        hidden, bottleneck = max(2 * dim, 256), max(dim // 2, 64)
        self.backbone = backbone  # only the backbone (and the DINO head) trains here
        self.head = DINOHead(dim, out_dim, hidden, bottleneck)
        self.teacher_backbone = copy.deepcopy(backbone)
        self.teacher_head = copy.deepcopy(self.head)
        for p in (*self.teacher_backbone.parameters(), *self.teacher_head.parameters()):
            p.requires_grad_(False)

    def pooled(self, backbone: nn.Module, x: torch.Tensor) -> torch.Tensor:
        feats = backbone.forward_features(x)  # type: ignore[operator]
        if feats.ndim == 4:  # a CNN feature map
            return feats.mean((2, 3))
        prefix = int(getattr(backbone, "num_prefix_tokens", 0))
        return feats[:, prefix:].mean(1)

    @torch.no_grad()
    def update_teacher(self, m: float) -> None:
        for student, teacher in (
            (self.backbone, self.teacher_backbone),
            (self.head, self.teacher_head),
        ):
            for ps, pt in zip(student.parameters(), teacher.parameters(), strict=True):
                pt.mul_(m).add_(ps.detach(), alpha=1 - m)
            for bs, bt in zip(student.buffers(), teacher.buffers(), strict=True):
                bt.copy_(bs)


class _DINOStudents(nn.ModuleDict):
    """One DINO student/teacher per backbone of E^c, keyed by the frames it distils on: ``both``
    for the paper's shared E^c (frames of both modalities pooled), ``vision`` and ``touch`` for a
    two-tower E^c (each tower on its own modality's frames, with its own head and centre).

    ``forward`` runs every student and teacher on its views, so a DDP wrapper's forward (gradient
    all-reduce) and Fabric's precision context apply to the DINO stage as to SimCLR's."""

    def forward(  # type: ignore[override]
        self, views: dict[str, list[torch.Tensor]]
    ) -> dict[str, tuple[list[torch.Tensor], list[torch.Tensor]]]:
        out = {}
        for k, module in self.items():
            d: Any = module
            student = [d.head(d.pooled(d.backbone, y)) for y in views[k]]
            with torch.no_grad():
                teacher = [d.teacher_head(d.pooled(d.teacher_backbone, y)) for y in views[k]]
            out[k] = (student, teacher)
        return out


def _dino_students(encoder: Any, out_dim: int) -> _DINOStudents:
    dim = encoder.embed_dim
    if encoder.touch_backbone is None:
        return _DINOStudents({"both": _DINO(encoder.backbone, dim, out_dim)})
    return _DINOStudents(
        {
            "vision": _DINO(encoder.backbone, dim, out_dim),
            "touch": _DINO(encoder.touch_backbone, dim, out_dim),
        }
    )


class DINOHead(nn.Module):
    """DINO's projection head: 3-layer MLP with GELU, L2-normalised bottleneck, weight-normed output."""

    def __init__(self, dim: int, out_dim: int, hidden: int, bottleneck: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, bottleneck),
        )
        self.last = nn.utils.parametrizations.weight_norm(
            nn.Linear(bottleneck, out_dim, bias=False)
        )
        self.last.parametrizations.weight.original0.data.fill_(1.0)  # type: ignore[union-attr]
        self.last.parametrizations.weight.original0.requires_grad_(False)  # type: ignore[union-attr]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last(nn.functional.normalize(self.mlp(x), dim=-1))


def dino_pretrain(
    cfg: Config, fabric: Any, encoder: Any, train: Any, run_dir: RunDir
) -> dict[str, Any]:
    """DINO self-distillation of E^c's backbone(s) on the training frames (in place).

    A shared E^c distils its one backbone on the frames of both modalities pooled into one image
    set; a two-tower E^c distils each tower on its own modality's frames (its own head, teacher
    and centre; the loss is the towers' mean, and one gradient-norm clip spans both towers).
    Under DDP the centre is the mean over every rank's batch. Two global views per frame (SimCLR's
    augmentation family, crops 0.4-1); student temperature 0.1, teacher 0.04, centre momentum
    0.9; the teacher's EMA momentum rises from ``dino_momentum`` to 1 on a cosine. No local crops
    (small images). Logged as stage ``dino``.
    """
    c = cfg.contrastive
    pre = from_config(cfg.data, train)
    dino = _dino_students(encoder, c.dino_out_dim)
    losses = nn.ModuleDict({k: DINOLoss(c.dino_out_dim) for k in dino}).to(fabric.device)
    params = [p for p in dino.parameters() if p.requires_grad]
    model, optimizer = setup_training(fabric, dino, params, cfg.run, "adamw", c.lr, c.weight_decay)
    raw: Any = model.module if hasattr(model, "module") else model
    loader = training_loader(fabric, train, c.batch_size, cfg.run.seed, cfg.data.num_workers)
    total = max(1, len(loader) * c.dino_epochs)
    state = {"step": 0}

    def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        m = 1 - (1 - c.dino_momentum) * (math.cos(math.pi * state["step"] / total) + 1) / 2
        if state["step"]:
            for student in raw.values():
                student.update_teacher(m)
        state["step"] += 1
        v, t = unit_pair(pre, fabric, batch)
        b = v.shape[0]
        frames = {"both": torch.cat([v, t]), "vision": v, "touch": t}
        views: dict[str, list[torch.Tensor]] = {k: [] for k in raw}
        for _ in range(2):
            for k in raw:
                y = simclr_augment(frames[k], crop_scale=(0.4, 1.0))
                views[k].append(
                    torch.cat([pre.norm(y[:b], "vision"), pre.norm(y[b:], "touch")])
                    if k == "both"
                    else pre.norm(y, k)
                )
        out = model(views)  # through the wrapper: DDP's gradient sync, Fabric's precision
        loss = [losses[k](student, teacher) for k, (student, teacher) in out.items()]
        return torch.stack(loss).mean(), {"teacher_momentum": m}

    return fit(
        fabric,
        model,
        optimizer,
        loader,
        step,
        c.dino_epochs,
        run_dir,
        stage="dino",
        warmup_epochs=c.warmup_epochs,
        grad_clip=3.0,
        log_every=cfg.run.log_every,
        progress=cfg.run.progress,
    )
