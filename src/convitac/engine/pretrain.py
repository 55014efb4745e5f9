"""Stage 1: SimCLR pretraining of the shared contrastive encoder ``E^c`` (Eq. 3-4).

Each training sample gives one (vision frame, touch frame) pair taken at the same point of its
sequences; both are augmented independently on the device and encoded by the one shared encoder.
Only the training split is used, so held-out objects stay unseen in both stages.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from convitac.config import Config
from convitac.data import create_dataset
from convitac.data.transforms import normalize, simclr_augment, to_unit
from convitac.engine.checkpoint import save_encoder
from convitac.engine.loop import RunDir, build_optimizer, fit, setup_fabric, training_loader
from convitac.losses.ntxent import NTXentLoss
from convitac.models import create_contrastive_encoder

ENCODER_FILE = "contrastive_encoder.safetensors"


def paired_frames(vision: torch.Tensor, touch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One random frame per sample from each sequence, at the same relative time.

    (B, Nv, 3, H, W), (B, Nt, 3, H, W) -> (B, 3, H, W), (B, 3, H, W).
    """
    b, nv, nt = vision.shape[0], vision.shape[1], touch.shape[1]
    jv = torch.randint(nv, (b,))
    jt = (jv * nt) // nv
    rows = torch.arange(b)
    return vision[rows, jv], touch[rows, jt]


def pretrain(cfg: Config, splits: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run Stage 1; returns ``{"run_dir", "encoder", "loss"}`` (encoder path on disk)."""
    fabric = setup_fabric(cfg.run)
    run_dir = RunDir(cfg, "pretrain", fabric)
    splits = splits if splits is not None else create_dataset(cfg)
    train = splits["train"]
    c = cfg.contrastive
    size = int(train[0]["vision"].shape[-1])
    encoder = create_contrastive_encoder(c.encoder, img_size=size, weights=c.weights)
    loss_fn = NTXentLoss(c.temperature, gather_distributed=True)
    optimizer = build_optimizer(list(encoder.parameters()), "adamw", c.lr, c.weight_decay)
    encoder, optimizer = fabric.setup(encoder, optimizer)
    loader = training_loader(fabric, train, c.batch_size, cfg.run.seed, cfg.data.num_workers)

    def views(x: torch.Tensor) -> torch.Tensor:
        x = to_unit(fabric.to_device(x))
        return normalize(simclr_augment(x) if c.augment else x)

    def step(batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        v, t = paired_frames(batch["vision"], batch["touch"])
        b = v.shape[0]
        if c.intra_modal:
            zv, zv2 = encoder(torch.cat([views(v), views(v)])).split(b)  # (B, proj) each
            zt, zt2 = encoder(torch.cat([views(t), views(t)])).split(b)
            cross = loss_fn(zv, zt)
            intra = 0.5 * (loss_fn(zv, zv2) + loss_fn(zt, zt2))
            return cross + intra, {"cross": float(cross.detach()), "intra": float(intra.detach())}
        # One pass per modality, so the projector's BatchNorm normalises each modality with its
        # own batch statistics; a joint pass leaves a constant vision/touch offset that stalled
        # learning on the synthetic world (see the README's notes on Stage 1).
        return loss_fn(encoder(views(v)), encoder(views(t))), {}

    summary = fit(
        fabric,
        encoder,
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
    )
    path = run_dir.path / ENCODER_FILE
    if fabric.is_global_zero:
        save_encoder(encoder.module if hasattr(encoder, "module") else encoder, path)
        fabric.print(
            f"stage 1 done: NT-Xent {summary.get('train_loss', float('nan')):.4f}; encoder written to {path}"
        )
    fabric.barrier()
    return {"run_dir": run_dir.path, "encoder": Path(path), "loss": summary.get("train_loss")}
