"""Every check a run's configuration allows before any data is generated or read.

A bad model argument used to surface only after the world had been generated (16-42 s) or, in a
study, after its Stage 1 had trained. :func:`preflight` is one pass over what needs no data: the
config's ranges, choices and impossible combinations (:func:`~convitac.config.validate`), the
launch settings (:func:`~convitac.engine.loop.check_run`), and the model's factory
arguments, by building the model once on the CPU from the frame shapes the config promises (a
placeholder class count; the model is thrown away). ``train`` and ``pretrain`` call it first;
``study``, ``tables`` and ``tune`` call it on every distinct cell before their first job.
"""

from __future__ import annotations

from pathlib import Path

import torch

from convitac.config import Config, validate
from convitac.errors import UserError

COMMANDS = ("train", "pretrain", "cell")


def _sample(cfg: Config) -> dict[str, torch.Tensor]:
    """A sample of the shape the config promises. A recorded dataset's frame counts are its own
    (``data.*_frames`` may not apply): there the counts are raised to what the model's options
    need, so a check that depends on them is left to the run, which knows them."""
    s, nv, nt = cfg.data.image_size, cfg.data.vision_frames, cfg.data.touch_frames
    if cfg.data.dataset != "synthetic":
        nv = nt = max(nv, nt, cfg.model.cec_frames or 1)
    return {"vision": torch.zeros(nv, 3, s, s), "touch": torch.zeros(nt, 3, s, s)}


def check_model(cfg: Config, command: str, contrastive: str | Path | None = None) -> None:
    """Build ``cfg``'s model (or Stage-1 encoder) from the config alone: its factory refuses bad
    arguments here, before any data. ``command``: ``train``, ``pretrain`` or ``cell`` (a study's
    Stage-2 cell, whose Stage-1 encoder the study trains first)."""
    from convitac.engine.train import model_kwargs
    from convitac.models import create_contrastive_encoder, create_model
    from convitac.models.baselines import SSL_BASELINES, base_name

    baseline = base_name(cfg.model.name)
    size = cfg.data.image_size
    grid = {"token_grid": cfg.model.token_grid} if cfg.model.token_grid else {}
    from convitac.models.contrastive import tower_kwargs

    towers = tower_kwargs(cfg.contrastive.towers)
    with torch.random.fork_rng(devices=[]):  # the caller's random state is left as it was
        if command == "pretrain" and baseline not in SSL_BASELINES:
            if baseline:
                return  # pretrain() names the right command itself
            create_contrastive_encoder(cfg.contrastive.encoder, img_size=size, **grid, **towers)
            return
        kwargs = model_kwargs(cfg, 2, _sample(cfg))
        if baseline:
            if baseline in SSL_BASELINES and command == "pretrain":
                kwargs.update(pretraining=True, num_samples=2)
            create_model(cfg.model.name, **kwargs)
            return
        encoder = None
        source = cfg.model.conditioning_source
        if cfg.model.conditioning != "none" and source == "stage1" and contrastive is not None:
            from convitac.engine.checkpoint import load_encoder

            encoder = load_encoder(contrastive)  # its architecture is the Stage-1 run's own
        elif cfg.model.conditioning != "none" and source != "learned":
            # a stand-in of the same architecture (a study trains the Stage 1 itself)
            encoder = create_contrastive_encoder(
                cfg.contrastive.encoder, img_size=size, **grid, **towers
            )
        create_model(cfg.model.name, **kwargs, contrastive_encoder=encoder)
        if cfg.model.conditioning == "none" and cfg.model.cec_image_size is not None:
            # no CEC here, but a value CEC would refuse is a mistake to say, not to carry on
            stand_in = create_contrastive_encoder(
                cfg.contrastive.encoder, img_size=size, token_grid=1
            )
            embed = getattr(getattr(stand_in, "backbone", None), "patch_embed", None)
            patch = embed.patch_size[0] if embed is not None else 1  # a CNN takes any size
            if cfg.model.cec_image_size % patch:
                raise UserError(
                    f"--model.cec_image_size {cfg.model.cec_image_size} is not a multiple of the "
                    f"contrastive encoder's {patch} px patches ({cfg.contrastive.encoder}); with "
                    "--model.conditioning none it is unused, but no CEC could take it"
                )


def preflight(cfg: Config, command: str = "train", contrastive: str | Path | None = None) -> Config:
    """Refuse, before any data, what ``cfg`` cannot run (all config problems in one error)."""
    from convitac.engine.loop import check_run
    from convitac.models.baselines import SSL_BASELINES, base_name

    if command not in COMMANDS:
        raise ValueError(f"command must be one of {COMMANDS}, got {command!r}")
    validate(cfg)  # ranges, choices and the combinations no command can use
    problems: list[str] = []
    if command in ("train", "cell") and cfg.train.epochs < 1:
        problems.append(
            f"train.epochs must be >= 1, got {cfg.train.epochs} (0 would evaluate and export an "
            "untrained model)"
        )
    if command == "pretrain" and cfg.contrastive.epochs < 1 and not base_name(cfg.model.name):
        problems.append(
            f"contrastive.epochs must be >= 1, got {cfg.contrastive.epochs} (0 would save an "
            "untrained encoder)"
        )
    if problems:
        raise UserError("invalid configuration: " + "; ".join(problems))
    check_run(cfg.run)
    baseline = base_name(cfg.model.name)
    if command == "train":
        if baseline in SSL_BASELINES:
            raise UserError(
                f"{cfg.model.name} is self-supervised: pretrain it with `convitac pretrain "
                f"--model.name {cfg.model.name}`, then fit its linear probe with `convitac probe RUN`"
            )
        needs = (
            not baseline
            and cfg.model.conditioning != "none"
            and cfg.model.conditioning_source == "stage1"
        )
        if needs and contrastive is None:
            raise UserError(
                f"conditioning {cfg.model.conditioning!r} needs a Stage-1 contrastive encoder: pass "
                "--contrastive-encoder PATH (written by `convitac pretrain`), train without CEC "
                "with --model.conditioning none, or run a control with "
                "--model.conditioning_source random_frozen|learned"
            )
        if contrastive is not None and not Path(contrastive).exists():
            raise UserError(f"--contrastive-encoder {contrastive}: no such file or directory")
    check_model(cfg, command, contrastive)
    return cfg
