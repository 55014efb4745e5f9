"""Self-supervised baselines end to end: pretrain, frozen linear probe selected on val."""

import json

import pytest
import torch

from convitac.config import build_config
from convitac.data import create_dataset
from convitac.engine.checkpoint import load_model_and_spec
from convitac.engine.evaluate import score
from convitac.engine.pretrain import pretrain
from convitac.engine.probe import probe
from convitac.engine.train import train
from tests.engine.test_engine import TINY


def _cfg(tmp_path, **over):
    return build_config(None, {**TINY, "run.out_dir": str(tmp_path), "probe.epochs": 6, **over})


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ssl")
    cfg = _cfg(tmp, **{"model.name": "test_ssvtp", "run.name": "ssvtp"})
    splits = create_dataset(cfg)
    res = pretrain(cfg, splits)
    return tmp, cfg, splits, res


def test_pretrain_writes_an_export_the_probe_reads(pretrained):
    _, _, _, res = pretrained
    spec = json.loads((res["encoder"] / "config.json").read_text())
    assert spec["stage"] == "pretrain" and spec["kwargs"]["pretraining"] is True
    assert json.loads((res["run_dir"] / "weights.json").read_text())["vision_trunk"] == {
        "init": "random"
    }
    rows = [
        json.loads(line) for line in (res["run_dir"] / "metrics.jsonl").read_text().splitlines()
    ]
    assert rows and all(r["stage"] == "pretrain" for r in rows)


def test_probe_selects_on_val_reports_best_test_separately_and_keeps_encoders_frozen(pretrained):
    _, cfg, splits, res = pretrained
    out = probe(cfg, res["run_dir"], splits)
    report = json.loads((out["run_dir"] / "probe.json").read_text())
    hist = report["history"]
    vals = [r["val_accuracy"] for r in hist]
    tests = [r["test_accuracy"] for r in hist]
    assert report["selected_epoch"] == vals.index(max(vals))  # first epoch with the best val
    assert report["best_test_over_epochs"]["accuracy"] == pytest.approx(max(tests))
    assert report["best_test_over_epochs"]["epoch"] == tests.index(max(tests))
    assert report["settings"]["features"] == "concat" and report["settings"]["optimizer"] == "adam"
    # The reported test accuracy is the selected probe's, scored like every other number.
    model, spec = load_model_and_spec(out["run_dir"] / "export")
    again = score(model, splits["test"], "material", spec["num_classes"])
    assert again["accuracy"] == pytest.approx(report["test"]["accuracy"])
    assert report["test"]["accuracy"] == pytest.approx(tests[report["selected_epoch"]], abs=1e-6)
    # Encoders are the pretrained ones, unchanged.
    pre, _ = load_model_and_spec(res["encoder"])
    for k, v in model.state_dict().items():
        if k.startswith(("vision_trunk.", "touch_trunk.")):
            assert torch.equal(v, pre.state_dict()[k])


def test_touch_and_go_preset_probes_touch_features_with_sgd(pretrained):
    _, cfg, splits, res = pretrained
    cfg = _cfg(
        pretrained[0],
        **{"model.name": "test_ssvtp", "probe.preset": "touch_and_go", "probe.epochs": 3},
    )
    out = probe(cfg, res["run_dir"], splits)
    report = json.loads((out["run_dir"] / "probe.json").read_text())
    assert out["run_dir"].name == "probe-material-touch"
    assert report["settings"]["optimizer"] == "sgd" and report["settings"]["lr"] == 1.0
    assert report["settings"]["milestones"] == [30, 40, 50]


def test_probe_errors_name_what_is_wrong(tmp_path, pretrained):
    _, cfg, splits, res = pretrained
    with pytest.raises(FileNotFoundError, match="no pretrained export"):
        probe(cfg, tmp_path, splits)
    bad = _cfg(tmp_path, **{"probe.preset": "linear"})
    with pytest.raises(ValueError, match="probe.preset must be one of"):
        probe(bad, res["run_dir"], splits)


def test_engine_refuses_a_baseline_in_the_wrong_command(tmp_path):
    with pytest.raises(ValueError, match="self-supervised.*convitac probe"):
        train(_cfg(tmp_path, **{"model.name": "test_vt_cmc"}))
    with pytest.raises(ValueError, match="trained end to end"):
        pretrain(_cfg(tmp_path, **{"model.name": "test_stam"}))
    with pytest.raises(ValueError, match="model.fusion is a ConViTac option"):
        train(_cfg(tmp_path, **{"model.name": "test_stam", "model.fusion": "sws"}))


def test_supervised_baseline_trains_with_model_kwargs(tmp_path):
    cfg = _cfg(
        tmp_path,
        **{
            "model.name": "test_vtfsa",
            "model.kwargs": "{tactile_input: difference}",
            "train.epochs": 1,
            # the demo preset's cheap CEC: a baseline has no CEC, so it records null
            "model.cec_frames": 1,
            "model.cec_image_size": 16,
        },
    )
    res = train(cfg)
    assert res["spec"]["kwargs"]["tactile_input"] == "difference"
    saved = (res["run_dir"] / "config.yaml").read_text()
    assert "cec_frames: null" in saved and "cec_image_size: null" in saved
    assert (res["run_dir"] / "eval.json").is_file() and (
        res["run_dir"] / "export" / "model.safetensors"
    ).is_file()
    with pytest.raises(ValueError, match="model.kwargs: expected a mapping"):
        _cfg(tmp_path, **{"model.kwargs": "3"})


def test_dino_stage_runs_before_simclr_and_changes_the_encoder(tmp_path):
    from safetensors.torch import load_file

    common = {"contrastive.encoder": "test_dino_vit", "contrastive.dino_out_dim": 32}
    plain = pretrain(_cfg(tmp_path, **common, **{"run.name": "plain"}))
    dino = pretrain(_cfg(tmp_path, **common, **{"run.name": "dino", "contrastive.dino_epochs": 1}))
    stages = {
        json.loads(line)["stage"]
        for line in (dino["run_dir"] / "metrics.jsonl").read_text().splitlines()
    }
    assert stages == {"dino", "pretrain"}
    a, b = load_file(str(plain["encoder"])), load_file(str(dino["encoder"]))
    assert "backbone.cls_token" in a  # the DINO layout keeps its class token
    assert json.loads((plain["run_dir"] / "weights.json").read_text()) == {
        "contrastive": {"init": "random"}
    }
    assert not torch.equal(
        a["backbone.blocks.0.attn.qkv.weight"], b["backbone.blocks.0.attn.qkv.weight"]
    )


# ---- issue 23: a probe knows its data; a pretraining export is not a classifier -----------------
def test_probe_without_config_uses_the_runs_data_and_its_export_evaluates(pretrained, capsys):
    from convitac.cli import main

    tmp, cfg, _, res = pretrained
    # the pretraining run's world is TINY's (160 samples, 24 objects), not the default world
    assert (
        main(["probe", str(res["run_dir"]), "--probe.epochs", "2", "--run.progress", "false"]) == 0
    )
    capsys.readouterr()
    probe_dir = res["run_dir"] / "probe-material-concat"
    report = json.loads((probe_dir / "probe.json").read_text())
    assert report["test"]["n"] < 160  # a split of the run's world, not of the default 3,000
    assert main(["eval", str(probe_dir / "export")]) == 0  # no "copied export?": it has a config
    assert "accuracy" in capsys.readouterr().out


def test_eval_and_explain_of_a_pretraining_export_say_what_it_is(pretrained, tmp_path, capsys):
    from convitac.cli import main

    _, _, _, res = pretrained
    assert main(["eval", str(res["run_dir"] / "export")]) == 2
    assert "pretraining export with no classifier" in capsys.readouterr().err
    assert main(["explain", str(res["run_dir"] / "export"), "--out", str(tmp_path / "x")]) == 2
    assert "no classifier to explain" in capsys.readouterr().err
