"""Distributed training, proven on CPU with gloo: two processes of batch b/2 train the model one
process of batch b trains (the same per-step loss, final weights and eval.json); each rank reads
disjoint samples that cover the epoch once; refusals (another world size on resume, FSDP,
SyncBatchNorm on CPU) say why.

Stage 1's loss over gathered embeddings is the single-process loss of the global batch:
``tests/losses/test_ntxent.py::test_gathered_loss_equals_the_global_batch_loss``.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from convitac.cli import main
from convitac.data.loader import BatchLoader

T = ["--synthetic.num_samples", "160", "--synthetic.num_objects", "24",
     "--data.image_size", "32", "--data.vision_frames", "2", "--data.touch_frames", "2",
     "--model.name", "test_convitac", "--model.conditioning", "none",
     "--train.epochs", "2", "--train.augment", "false", "--run.progress", "false",
     "--run.precision", "32-true", "--run.log_every", "1", "--accelerator", "cpu"]  # fmt: skip


def test_each_rank_reads_disjoint_samples_that_cover_the_epoch_once():
    data = list(range(50))
    single = BatchLoader(data, 8, shuffle=True, drop_last=True, seed=3)
    ranks = [
        BatchLoader(data, 4, shuffle=True, drop_last=True, seed=3, rank=r, world_size=2)
        for r in range(2)
    ]
    for epoch in range(3):
        for ld in (single, *ranks):
            ld.set_epoch(epoch)
        one = single.plan()
        two = [ld.plan() for ld in ranks]
        assert len(one) == len(two[0]) == len(two[1]) == 50 // 8
        for step, batch in enumerate(one):
            a, b = two[0][step], two[1][step]
            assert not set(a) & set(b)  # disjoint
            assert sorted([*a, *b]) == sorted(batch)  # together: the single process's batch
        seen = np.concatenate([np.concatenate(t) for t in two])
        assert len(set(seen.tolist())) == len(seen)  # no sample twice in an epoch


def _losses(run: Path) -> list[float]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    return [r["loss"] for r in rows if "loss" in r and "train_loss" not in r]


def _parity(tmp_path, extra, epochs):
    """One process at batch 16 against two gloo processes at batch 8: the per-step loss and the
    final weights agree within float tolerance."""
    out = ["--run.out_dir", str(tmp_path), "--train.epochs", str(epochs), *extra]
    assert main(["train", *T, *out, "--run.name", "one", "--train.batch_size", "16"]) == 0
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node", "2", "-m", "convitac", "train", *T, *out,
           "--run.name", "two", "--train.batch_size", "8", "--run.devices", "2",
           "--run.strategy", "ddp"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    one, two = tmp_path / "one", tmp_path / "two"
    assert json.loads((two / "run.json").read_text())["world_size"] == 2
    la, lb = _losses(one), _losses(two)
    assert len(la) == len(lb) >= 2 * epochs
    diff = np.abs(np.array(la) - np.array(lb))
    print(f"per-step loss, 1x16 vs 2x8: max |difference| {diff.max():.2e} over {len(la)} steps")
    assert diff.max() < 1e-4
    wa = load_file(one / "export" / "model.safetensors")
    wb = load_file(two / "export" / "model.safetensors")
    assert wa.keys() == wb.keys()
    worst = max(float((wa[k] - wb[k]).abs().max()) for k in wa)
    print(f"final weights: max |difference| {worst:.2e}")
    assert worst < 1e-4
    ea = json.loads((one / "eval.json").read_text())
    eb = json.loads((two / "eval.json").read_text())
    for key in ("accuracy", "macro_f1", "confusion", "n", "best_epoch"):
        assert ea[key] == eb[key], key
    return one, two, out


@pytest.mark.slow
def test_two_processes_of_half_the_batch_train_what_one_process_trains(tmp_path):
    _, two, out = _parity(tmp_path, [], 5)
    # a resume under another world size is refused, naming both
    args = ["train", *T, *out, "--run.name", "two", "--train.batch_size", "8"]
    state = torch.load(two / "last.ckpt", weights_only=False)
    state["epoch"] = 4  # as if killed before its last epoch
    torch.save(state, two / "last.ckpt")
    assert main([*args, "--run.resume", "last"]) == 2


# ConViTac with CEC (a frozen E^c: random weights stand in for Stage 1's, same code path), its
# tokens cached once per split or computed every step: the paper's model under DDP
CEC = ["--model.conditioning", "both", "--model.conditioning_source", "random_frozen",
       "--model.cec_frames", "null", "--model.cec_image_size", "null",
       "--contrastive.encoder", "test_vit", "--model.token_grid", "2"]  # fmt: skip


# SGD without warm-up or clipping: its step is proportional to the gradient, so gradients summed
# over the ranks instead of averaged move the weights far beyond the tolerance (seen: a per-step
# loss off by 2.0). Adam normalises the gradient's scale away, so does clipping to norm 1, and
# under the default 1-epoch warm-up the steps are small: with those settings this test passed with
# the summed gradients.
LOUD = ["--train.optimizer", "sgd", "--train.lr", "0.5", "--train.warmup_epochs", "0",
        "--train.grad_clip", "null"]  # fmt: skip


# the default (tokens cached once) in make test; computed every step in make test-all
@pytest.mark.parametrize("cache", ["true", pytest.param("false", marks=pytest.mark.slow)])
def test_ddp_parity_with_cec_cached_and_uncached_tokens(tmp_path, cache):
    _parity(tmp_path, [*CEC, *LOUD, "--train.cache_contrastive", cache], 1)


def test_ddp_spawn_is_refused_with_the_reason(capsys):
    assert main(["train", *T, "--run.strategy", "ddp_spawn", "--run.devices", "2"]) == 2
    assert "ddp_spawn is refused" in capsys.readouterr().err


def test_fsdp_and_cpu_sync_batchnorm_are_refused_with_the_reason(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path), "--run.name", "x"]
    assert main(["train", *T, *out, "--run.strategy", "fsdp"]) == 2
    assert "full state dict" in capsys.readouterr().err
    assert main(["train", *T, *out, "--run.sync_batchnorm", "true"]) == 2
    assert "SyncBatchNorm runs on CUDA" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_resume_under_another_world_size_is_refused(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path), "--run.name", "r", "--train.epochs", "2"]
    assert main(["train", *T, *out]) == 0
    ckpt = tmp_path / "r" / "last.ckpt"
    state = torch.load(ckpt, weights_only=False)
    assert state["world_size"] == 1
    state.update(world_size=2, epoch=1)  # as a two-process run killed after its first epoch
    torch.save(state, ckpt)
    assert main(["train", *T, *out, "--run.resume", "last"]) == 2
    assert "2 process(es), this one has 1" in capsys.readouterr().err
