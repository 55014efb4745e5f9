"""Stage 1 on more pairs than there are labels: the transductive protocol, recorded wherever it
is used, and unlabelled pairs from a folder or LeRobot dataset."""

import csv
import json

import torch

from convitac.cli import main
from convitac.experiments.results import read_rows

T = ["--synthetic.num_samples", "96", "--synthetic.num_objects", "24", "--data.image_size", "32",
     "--data.vision_frames", "2", "--data.touch_frames", "2", "--model.name", "test_convitac",
     "--contrastive.encoder", "test_vit", "--contrastive.epochs", "1", "--train.epochs", "1",
     "--run.progress", "false"]  # fmt: skip


def test_a_transductive_stage1_trains_on_val_and_test_pairs_and_says_so(tmp_path, capsys):
    out = ["--run.out_dir", str(tmp_path)]
    assert main(["pretrain", *T, *out, "--run.name", "p"]) == 0
    assert "stage 1 pairs" not in capsys.readouterr().out
    assert "transductive" not in json.loads((tmp_path / "p" / "run.json").read_text())
    assert (
        main(["pretrain", *T, *out, "--run.name", "pt", "--contrastive.transductive", "true"]) == 0
    )
    text = capsys.readouterr().out
    assert "stage 1 pairs: 96 (train" in text and "val" in text and "test" in text
    assert "transductive: it sees the val and test pairs" in text
    assert json.loads((tmp_path / "pt" / "run.json").read_text())["transductive"] is True
    # a Stage-2 run on that encoder records it too (its contrastive settings are the encoder's)
    assert main(["train", *T, *out, "--run.name", "c", "--model.conditioning", "both",
                 "--contrastive-encoder", str(tmp_path / "pt")]) == 0  # fmt: skip
    assert json.loads((tmp_path / "c" / "run.json").read_text())["transductive"] is True


def test_the_transductive_flag_reaches_the_study_cells_and_report(tmp_path, capsys):
    study = tmp_path / "s"
    assert main(["study", "--variants", "cec", "cec_td:contrastive.transductive=true",
                 "--seeds", "0", *T, "--out", str(study)]) == 0  # fmt: skip
    rows = {r["variant"]: r for r in read_rows(study / "results.csv")}
    assert rows["cec_td"]["stage1_transductive"] is True
    assert rows["cec"]["stage1_transductive"] is False
    assert "**Transductive:** 1 of 2 encoders" in (study / "results.md").read_text()


def test_unlabelled_pairs_from_a_folder_dataset_join_stage1(tmp_path, capsys):
    extra = tmp_path / "extra"
    data = ["--synthetic.num_samples", "40", *T[2 : T.index("--model.name")]]
    assert main(["data", "synth", *data, "--synthetic.seed", "5", "--out", str(extra)]) == 0
    manifest = list(csv.DictReader((extra / "manifest.csv").open()))
    capsys.readouterr()
    assert main(["pretrain", *T, "--run.out_dir", str(tmp_path), "--run.name", "u",
                 "--contrastive.unlabelled", str(extra)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    import re

    total, train, extra_n = map(
        int, re.search(r"stage 1 pairs: (\d+) \(train (\d+), unlabelled (\d+)\)", text).groups()
    )
    assert extra_n == len(manifest) == 40 and total == train + 40
    assert "transductive" not in json.loads((tmp_path / "u" / "run.json").read_text())


# ---- one encoder per modality (contrastive.towers separate) -------------------------------------
def test_a_two_tower_encoder_routes_each_modality_and_both_towers_learn(tmp_path):
    import torch

    from convitac.engine.checkpoint import load_encoder, save_encoder
    from convitac.losses.ntxent import NTXentLoss
    from convitac.models import create_contrastive_encoder

    torch.manual_seed(0)
    shared = create_contrastive_encoder("test_vit", img_size=32)
    assert "towers" not in shared.config and shared.touch_backbone is None
    assert not any(k.startswith("touch_") for k in shared.state_dict())
    torch.manual_seed(0)
    again = create_contrastive_encoder("test_vit", img_size=32)
    torch.manual_seed(0)
    two = create_contrastive_encoder("test_vit", img_size=32, towers="separate")
    # the shared parts draw their weights first, as a one-tower encoder's
    for k, v in again.state_dict().items():
        assert torch.equal(two.state_dict()[k], v), k
    x = torch.rand(4, 3, 32, 32)
    assert torch.equal(shared.forward_tokens(x, "touch"), shared.forward_tokens(x, "vision"))
    assert not torch.allclose(two.forward_tokens(x, "touch"), two.forward_tokens(x, "vision"))
    loss = NTXentLoss(0.1)(two(x, "vision"), two(torch.rand(4, 3, 32, 32), "touch"))
    loss.backward()
    for part in ("backbone", "projector", "touch_backbone", "touch_projector"):
        grads = [p.grad for p in getattr(two, part).parameters()]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), part
    path = save_encoder(two, tmp_path / "e.safetensors")
    back = load_encoder(path)
    assert back.towers == "separate"
    assert torch.allclose(back.forward_tokens(x, "touch"), two.forward_tokens(x, "touch"))


def test_pretrain_and_train_with_two_towers(tmp_path):
    out = ["--run.out_dir", str(tmp_path)]
    assert main(["pretrain", *T, *out, "--run.name", "p2", "--contrastive.towers", "separate"]) == 0
    assert main(["train", *T, *out, "--run.name", "c2", "--model.conditioning", "both",
                 "--contrastive-encoder", str(tmp_path / "p2")]) == 0  # fmt: skip


def test_dino_on_a_two_tower_encoder_distils_each_tower(tmp_path, monkeypatch):
    # Table III's DINO row on a two-tower E^c: the DINO stage trains each tower (on its own
    # modality's frames, with its own head and centre); a shared E^c keeps one student.
    from convitac.engine import pretrain as stage1

    seen = {}
    fit = stage1.fit

    def spy(fabric, model, *args, stage="pretrain", **kwargs):
        if stage != "dino":
            return fit(fabric, model, *args, stage=stage, **kwargs)
        students = model.module if hasattr(model, "module") else model
        before = {
            k: [p.detach().clone() for p in d.backbone.parameters()] for k, d in students.items()
        }
        out = fit(fabric, model, *args, stage=stage, **kwargs)
        seen.update({
            k: any(not torch.equal(a, b) for a, b in zip(before[k], d.backbone.parameters(), strict=True))
            for k, d in students.items()
        })  # fmt: skip
        return out

    monkeypatch.setattr(stage1, "fit", spy)
    out = ["--run.out_dir", str(tmp_path), "--contrastive.encoder", "test_dino_vit",
           "--contrastive.dino_out_dim", "32", "--contrastive.dino_epochs", "1"]  # fmt: skip
    assert main(["pretrain", *T, *out, "--run.name", "one"]) == 0
    assert seen == {"both": True}
    seen.clear()
    assert (
        main(["pretrain", *T, *out, "--run.name", "two", "--contrastive.towers", "separate"]) == 0
    )
    assert seen == {"vision": True, "touch": True}
    stages = {
        json.loads(line)["stage"]
        for line in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()
    }
    assert stages == {"dino", "pretrain"}


def test_a_two_tower_encoders_retrieval_is_scored_on_its_projections():
    """Its towers' tokens live in two spaces; the projections are the one space training aligns.
    Here the touch tower gives the negated tokens of the vision tower and its projector undoes
    the sign: every pair is found in the projections, none would be among the tokens."""
    import copy

    import torch

    from convitac.data.worlds.procedural import SyntheticWorld
    from convitac.engine.pretrain import stage1_val_score
    from convitac.models import create_contrastive_encoder
    from tests.engine.test_stage1_val import _Fabric, _Pre

    torch.manual_seed(0)
    enc = create_contrastive_encoder("test_vit", img_size=32, towers="separate")
    enc.touch_backbone = copy.deepcopy(enc.backbone)
    with torch.no_grad():
        enc.touch_backbone.norm.weight.neg_()
        enc.touch_backbone.norm.bias.neg_()
        enc.touch_projector = copy.deepcopy(enc.projector)
        enc.touch_projector[0].weight.neg_()
    world = SyntheticWorld(num_objects=24, image_size=32, vision_frames=2, touch_frames=2, seed=3)
    ds = world.generate(48)
    ds.touch[:] = ds.vision  # each touch frame is its camera frame
    x = torch.rand(2, 3, 32, 32)
    enc.eval()
    assert torch.allclose(enc.forward_tokens(x, "touch"), -enc.forward_tokens(x, "vision"))
    score = stage1_val_score(enc, ds, _Pre(), _Fabric(), 0.1, 16)
    assert score["val_top1"] == 1.0
