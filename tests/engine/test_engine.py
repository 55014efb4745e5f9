import json

import numpy as np
import pytest
import torch

from convitac.config import DEMO_QUICK, build_config
from convitac.engine.pretrain import pretrain
from convitac.engine.train import train

TINY = {
    **DEMO_QUICK,  # the demo's smoke settings, a little larger and in fp32
    "synthetic.num_samples": 160,
    "contrastive.batch_size": 32,
    "train.epochs": 2,
    "train.batch_size": 32,
    "run.progress": "false",
    "run.precision": "32-true",
}


def _cfg(tmp_path, **over):
    return build_config(None, {**TINY, "run.out_dir": str(tmp_path), **over})


def test_pretrain_then_train_with_cec_writes_a_complete_run(tmp_path):
    cfg = _cfg(tmp_path, **{"run.name": "pre"})
    stage1 = pretrain(cfg)
    assert stage1["encoder"].is_file() and np.isfinite(stage1["loss"])
    cfg = _cfg(tmp_path, **{"run.name": "tr", "data.val_fraction": 0.15})
    res = train(cfg, stage1["encoder"])
    run = res["run_dir"]
    for f in (
        "config.yaml",
        "run.json",
        "metrics.jsonl",
        "metrics.csv",
        "last.ckpt",
        "best.ckpt",
        "eval.json",
        "export/model.safetensors",
        "export/config.json",
    ):
        assert (run / f).is_file(), f
    meta = json.loads((run / "run.json").read_text())
    assert meta["version"] and meta["git_sha"]
    assert (
        0.0 <= res["test"]["accuracy"] <= 1.0
        and len(res["test"]["confusion"]) == res["spec"]["num_classes"]
    )
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("val_accuracy" in r for r in rows)


def test_cec_without_an_encoder_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="needs a Stage-1 contrastive encoder"):
        train(_cfg(tmp_path))


def test_missing_task_labels_fail_clearly(tmp_path, tiny_data):
    cfg = _cfg(tmp_path, **{"model.conditioning": "none"})
    splits = {"train": tiny_data.subset(np.arange(64)), "test": tiny_data.subset(np.arange(64, 96))}
    splits["train"].labels["grasp"][:] = -1
    cfg.data.task = "grasp"
    with pytest.raises(ValueError, match="has no 'grasp' labels"):
        train(cfg, None, splits)


def test_resume_mid_epoch_continues_exactly(tmp_path):
    over = {
        "model.conditioning": "none",
        "train.epochs": 2,
        "run.ckpt_every": 3,
        "synthetic.num_samples": 200,
    }
    full = train(_cfg(tmp_path, **{**over, "run.name": "full"}))
    ref = torch.load(full["run_dir"] / "last.ckpt", weights_only=True)
    # interrupted run: copy the mid-epoch checkpoint (global step 3) and resume from it
    part = _cfg(tmp_path, **{**over, "run.name": "part", "train.epochs": 2})
    import shutil

    from convitac.engine import loop

    seen = []
    original = loop.atomic_save

    def spy(obj, path):
        if obj.get("global_step") == 3:
            seen.append(path.parent / "step3.ckpt")
            original(obj, seen[-1])
        return original(obj, path)

    loop.atomic_save = spy
    try:
        train(part)
    finally:
        loop.atomic_save = original
    assert seen and seen[0].is_file()
    resumed = _cfg(tmp_path, **{**over, "run.name": "resumed", "run.resume": str(seen[0])})
    shutil.copy(seen[0], tmp_path / "copy.ckpt")
    res = train(resumed)
    got = torch.load(res["run_dir"] / "last.ckpt", weights_only=True)
    assert got["global_step"] == ref["global_step"]
    for k, v in ref["model"].items():
        assert torch.allclose(got["model"][k], v, atol=1e-6), k

    # The resumed epoch's train_loss averages the whole epoch (running sums travel in the checkpoint).
    def epoch_loss(run, epoch):
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        return [r["train_loss"] for r in rows if "train_loss" in r and r["epoch"] == epoch][0]

    mid = torch.load(seen[0], weights_only=True)
    assert mid["step_in_epoch"] > 0  # the resume starts inside an epoch
    e = mid["epoch"]
    assert epoch_loss(res["run_dir"], e) == pytest.approx(epoch_loss(full["run_dir"], e), rel=1e-5)


def test_resume_removes_orphan_temp_files_and_replayed_log_rows(tmp_path):
    over = {"model.conditioning": "none", "train.epochs": 1, "run.name": "k"}
    res = train(_cfg(tmp_path, **over))
    run = res["run_dir"]
    step = torch.load(run / "last.ckpt", weights_only=True)["global_step"]
    (run / ".last.ckpt.tmp4242").write_bytes(b"half a checkpoint")  # a write killed by kill -9
    with (run / "metrics.jsonl").open("a") as fh:
        fh.write(json.dumps({"stage": "train", "epoch": 1, "step": step + 5, "loss": 1.0}) + "\n")
    train(_cfg(tmp_path, **over, **{"run.resume": "last"}))
    assert not list(run.glob(".*.tmp*"))
    steps = [json.loads(x).get("step", 0) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) == step


def test_tiny_model_learns_an_easy_setting_well_above_chance(tmp_path):
    # roughness is in the touch micro-geometry: an easy, seeded task for a tiny network
    cfg = _cfg(
        tmp_path,
        **{
            "model.conditioning": "none",
            "synthetic.version": 2,  # v2: roughness is felt (v3 makes it need both modalities)
            "data.task": "roughness",
            "synthetic.distractors": 0,
            "synthetic.num_objects": 64,
            "synthetic.num_samples": 1024,
            "data.image_size": 48,
            "train.epochs": 6,
            "train.lr": 0.003,
        },
    )
    res = train(cfg)
    assert res["test"]["accuracy"] > res["test"]["chance"] + 0.25, res["test"]


def test_class_count_comes_from_the_dataset_not_the_labels_seen(tmp_path, tiny_data):
    from convitac.data.tasks import declared_classes, select_task

    cfg = _cfg(tmp_path)
    assert declared_classes(cfg)["material"] == cfg.synthetic.num_materials
    few = tiny_data.subset(np.flatnonzero(tiny_data.labels["material"] < 3))  # only classes 0..2
    _, n = select_task({"train": few}, "material", "synthetic", declared_classes(cfg)["material"])
    assert n == cfg.synthetic.num_materials
    cfg.data.dataset = "touch_and_go"
    assert declared_classes(cfg) == {"material": 20, "hardness": 2, "roughness": 2}


def test_pretrain_with_intra_modal_views_logs_both_terms(tmp_path):
    cfg = _cfg(
        tmp_path, **{"run.name": "intra", "contrastive.intra_modal": "true", "run.log_every": 1}
    )
    res = pretrain(cfg)
    rows = [
        json.loads(line) for line in (res["run_dir"] / "metrics.jsonl").read_text().splitlines()
    ]
    steps = [r for r in rows if "cross" in r]
    assert steps and all(np.isfinite(r["cross"]) and np.isfinite(r["intra"]) for r in steps)


def test_resume_last_needs_a_run_name_and_a_rerun_starts_a_fresh_log(tmp_path):
    with pytest.raises(ValueError, match="needs --run.name"):
        train(_cfg(tmp_path, **{"model.conditioning": "none", "run.resume": "last"}))
    over = {
        "model.conditioning": "none",
        "train.epochs": 1,
        "run.name": "again",
        "run.log_every": 1000,
    }
    train(_cfg(tmp_path, **over))
    res = train(_cfg(tmp_path, **over, **{"run.overwrite": "true"}))
    rows = (res["run_dir"] / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 1  # one epoch row, not two runs' rows mixed


def test_resume_keeps_the_best_score_and_checkpoint(tmp_path):
    over = {"model.conditioning": "none", "train.epochs": 2, "run.name": "r"}
    res = train(_cfg(tmp_path, **over))
    best = res["run_dir"] / "best.ckpt"
    # pretend the interrupted run had already found an unbeatable checkpoint at epoch 0
    state = torch.load(best, weights_only=True)
    state.update(val_accuracy=2.0, epoch=0)
    torch.save(state, best)
    last = torch.load(res["run_dir"] / "last.ckpt", weights_only=True)
    last.update(epoch=1, step_in_epoch=0)  # resume with one epoch left to run
    torch.save(last, res["run_dir"] / "last.ckpt")
    again = train(_cfg(tmp_path, **{**over, "run.resume": "last"}))
    kept = torch.load(best, weights_only=True)
    assert kept["val_accuracy"] == 2.0 and kept["epoch"] == 0  # not overwritten by a worse epoch
    assert again["best_epoch"] == 0


@pytest.mark.parametrize("source", ["learned", "random_frozen"])
def test_controls_train_without_stage1_and_reload(tmp_path, source):
    from convitac.engine.checkpoint import load_model

    cfg = _cfg(
        tmp_path,
        **{"model.conditioning_source": source, "train.epochs": 1, "run.name": source},
    )
    res = train(cfg)  # no contrastive encoder file: the controls need none
    assert res["test"] is not None and res["spec"]["kwargs"]["conditioning_source"] == source
    model = load_model(res["run_dir"] / "export")
    if source == "learned":
        assert model.cec.encoder is None and model.cec.queries.shape[0] == 2 * 2 * 16
    else:
        assert not any(p.requires_grad for p in model.cec.encoder.parameters())


def test_eval_json_and_export_come_from_best_ckpt(tmp_path):
    from convitac.engine.checkpoint import load_model

    res = train(
        _cfg(tmp_path, **{"model.conditioning": "none", "train.epochs": 3, "run.name": "b"})
    )
    run = res["run_dir"]
    best = torch.load(run / "best.ckpt", weights_only=True)
    exported = load_model(run / "export").state_dict()
    for k, v in best["model"].items():
        assert torch.equal(exported[k], v), k
    report = json.loads((run / "eval.json").read_text())
    assert report["best_epoch"] == best["epoch"] == res["best_epoch"]
    assert report["accuracy"] == res["test"]["accuracy"]
    # val accuracy recorded at selection time equals the reported val score of best.ckpt
    assert best["val_accuracy"] == pytest.approx(res["val"]["accuracy"])
