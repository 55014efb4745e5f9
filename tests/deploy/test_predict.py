"""Using a trained model: predict on frames, manifests and videos, the Predictor, ONNX, the card."""

import csv
import json

import numpy as np
import pytest
import torch
from PIL import Image

import convitac
from convitac.cli import main
from convitac.config import build_config
from convitac.engine.train import train
from convitac.errors import DataError, UserError
from tests.engine.test_engine import TINY


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pred")
    cfg = build_config(
        None,
        {
            **TINY,
            "run.out_dir": str(tmp),
            "run.name": "m",
            "model.conditioning": "none",
            "train.epochs": 1,
        },
    )
    res = train(cfg)
    world = tmp / "world"
    args = ["data", "synth", "--out", str(world), "--videos", "--data.image_size", "32"]
    args += [
        "--data.vision_frames",
        "2",
        "--data.touch_frames",
        "2",
        "--synthetic.num_samples",
        "40",
    ]
    args += ["--synthetic.num_objects", "24"]
    assert main(args) == 0
    return tmp, res, world


def test_export_carries_classes_inputs_and_a_model_card(trained):
    _, res, _ = trained
    spec = json.loads((res["run_dir"] / "export" / "config.json").read_text())
    assert spec["task"] == "material" and spec["class_names"][:2] == [
        "ochre-ridged",
        "ochre-pitted",
    ]
    assert spec["input"]["image_size"] == 32 and spec["input"]["vision_frames"] == 2
    assert spec["input"]["mean"] == [0.485, 0.456, 0.406]
    card = (res["run_dir"] / "export" / "README.md").read_text()
    assert (
        card.startswith("---\nlibrary_name: convitac") and f"{res['test']['accuracy']:.4f}" in card
    )


def test_predictor_agrees_with_the_model_on_arrays_images_paths_and_layouts(trained):
    _, res, world = trained
    predictor = convitac.Predictor.from_pretrained(res["run_dir"])
    rows = list(csv.DictReader((world / "manifest.csv").open()))
    vpaths = [world / p for p in rows[0]["vision"].split(";")]
    tpaths = [world / p for p in rows[0]["touch"].split(";")]
    v = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in vpaths])  # (N, H, W, 3)
    t = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in tpaths])
    a = predictor(v, t)
    b = predictor(torch.from_numpy(v).permute(0, 3, 1, 2), torch.from_numpy(t).permute(0, 3, 1, 2))
    c = predictor([str(p) for p in vpaths], [str(p) for p in tpaths])
    d = predictor(
        [Image.open(p).convert("RGBA") for p in vpaths],
        [Image.open(p).convert("L").convert("RGB") for p in tpaths],
    )
    assert a.label == b.label == c.label and a.probability == pytest.approx(c.probability)
    assert d.top[0][0] in predictor.class_names
    # Against the model itself on the training pipeline's tensors.
    model = convitac.load_model(res["run_dir"] / "export")
    x_v = torch.from_numpy(v).permute(0, 3, 1, 2)[None].float() / 255
    x_t = torch.from_numpy(t).permute(0, 3, 1, 2)[None].float() / 255
    from convitac.data.transforms import normalize

    with torch.no_grad():
        probs = torch.softmax(model(normalize(x_v), normalize(x_t)), 1)[0]
    assert a.probability == pytest.approx(float(probs.max()), abs=1e-5) and a.label == int(
        probs.argmax()
    )
    assert [n for n, _ in a.top] == [
        predictor.class_names[i] for i in probs.topk(3).indices.tolist()
    ]
    with pytest.raises(ValueError, match="the model takes 2 frames per sample, got 1"):
        predictor(v[:1], t)
    with pytest.raises(ValueError, match="expected uint8"):
        predictor(v.astype(np.float32), t)


def test_stream_matches_the_windowed_model(trained):
    _, res, world = trained
    predictor = convitac.Predictor.from_pretrained(res["run_dir"] / "export")
    frames = np.random.default_rng(0).integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    stream = predictor.stream(stride=2)
    outs = [stream.push(frames[i], frames[5 - i]) for i in range(6)]
    assert [o is None for o in outs] == [True, False, True, False, True, False]
    want = predictor(frames[2:4], np.stack([frames[3], frames[2]]))  # the window ending at push 4
    assert outs[3].probability == pytest.approx(want.probability) and outs[3].source == {"frame": 3}


def test_cli_predict_every_input_form(trained, capsys, tmp_path):
    tmp, res, world = trained
    rows = list(csv.DictReader((world / "manifest.csv").open()))
    vis = [str(world / p) for p in rows[0]["vision"].split(";")]
    tac = [str(world / p) for p in rows[0]["touch"].split(";")]
    assert main(["predict", str(res["run_dir"]), "--vision", *vis, "--touch", *tac]) == 0
    assert "1 prediction(s)" in capsys.readouterr().out
    out = tmp_path / "preds.csv"
    assert (
        main(
            [
                "predict",
                str(res["run_dir"]),
                "--manifest",
                str(world / "manifest.csv"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    preds = list(csv.DictReader(out.open()))
    assert len(preds) == len(rows) and {
        "row",
        "class",
        "probability",
        "top1",
        "top3_probability",
        "true",
    } <= set(preds[0])
    acc = np.mean([p["class"] == p["true"] for p in preds])
    assert f"accuracy {acc:.3f} on {len(rows)} labelled input(s)" in text
    jl = tmp_path / "v.jsonl"
    args = [
        "predict",
        str(res["run_dir"]),
        "--vision-video",
        str(world / "vision.mp4"),
        "--touch-video",
    ]
    args += [
        str(world / "touch.mp4"),
        "--labels",
        str(world / "frames.csv"),
        "--stride",
        "2",
        "--out",
        str(jl),
    ]
    assert main(args) == 0
    lines = [json.loads(line) for line in jl.read_text().splitlines()]
    frames = list(csv.DictReader((world / "frames.csv").open()))
    assert len(lines) == len(frames) // 2 and all(frames[r["frame"]]["last"] == "1" for r in lines)
    assert "accuracy" in capsys.readouterr().out


def test_predict_errors_name_the_file_and_what_was_expected(trained, tmp_path, capsys):
    _, res, world = trained
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    assert (
        main(
            [
                "predict",
                str(res["run_dir"]),
                "--vision",
                str(bad),
                str(bad),
                "--touch",
                str(bad),
                str(bad),
            ]
        )
        == 2
    )
    assert f"unreadable image {bad}" in capsys.readouterr().err
    one = world / "vision" / "000000_0.png"
    assert (
        main(["predict", str(res["run_dir"]), "--vision", str(one), "--touch", str(one), str(one)])
        == 2
    )
    assert "vision: the model takes 2 frames per sample, got 1" in capsys.readouterr().err
    m = tmp_path / "m.csv"
    m.write_text("vision,touch\nvision/000000_0.png,touch/000000_0.png\n")
    (tmp_path / "vision").mkdir()
    with pytest.raises(DataError, match="row 2: 1 vision frame.*the model takes 2"):
        from convitac.deploy.predict import Predictor, read_manifest

        read_manifest(m, Predictor.from_pretrained(res["run_dir"]))
    assert main(["predict", str(res["run_dir"])]) == 2
    assert "give exactly one input" in capsys.readouterr().err
    assert (
        main(
            [
                "predict",
                str(res["run_dir"]),
                "--vision-video",
                str(tmp_path / "no.mp4"),
                "--touch-video",
                str(tmp_path / "no.mp4"),
            ]
        )
        == 2
    )
    assert "no video file at" in capsys.readouterr().err


@pytest.mark.parametrize("conditioning", ["none", "both"])
def test_onnx_export_matches_pytorch(tmp_path, conditioning):
    pytest.importorskip("onnxruntime")
    from convitac.deploy.onnx import export_onnx, onnx_parity

    torch.manual_seed(0)
    model = convitac.create_model(
        "test_convitac",
        num_classes=4,
        img_size=32,
        vision_frames=2,
        touch_frames=3,
        conditioning=conditioning,
    )
    spec = {"kwargs": {"img_size": 32, "vision_frames": 2, "touch_frames": 3}}
    path = export_onnx(model, spec, tmp_path / "model.onnx")
    assert onnx_parity(model, path, batch=1) < 1e-4 and onnx_parity(model, path, batch=5) < 1e-4
    # int8: the quantised graph loads and stays near fp32
    import onnxruntime as ort

    from convitac.deploy.predict import int8_onnx

    session = ort.InferenceSession(str(int8_onnx(path)), providers=["CPUExecutionProvider"])
    v, t = torch.randn(16, 2, 3, 32, 32), torch.randn(16, 3, 3, 32, 32)
    with torch.no_grad():
        want = model(v, t)
        want = (want["logits"] if isinstance(want, dict) else want).numpy()
    got = session.run(None, {"vision": v.numpy(), "touch": t.numpy()})[0]
    # near fp32, scale-free: an untrained 32-wide model's logits lie close together, so an absolute
    # bound is arbitrary (int8's error is 0.4-0.6 on a spread of 1.5-2.8 here); the quantised logits
    # must follow the fp32 ones (a wrong weight or input order gives a correlation near 0)
    assert got.shape == want.shape
    assert np.corrcoef(got.ravel(), want.ravel())[0, 1] > 0.95


@pytest.mark.slow
@pytest.mark.parametrize("name", ["test_vt_cmc", "test_stam", "test_vtfsa", "test_calandra"])
def test_onnx_export_of_the_baselines(tmp_path, name):
    pytest.importorskip("onnxruntime")
    from convitac.deploy.onnx import export_onnx, onnx_parity

    model = convitac.create_model(name, num_classes=3, img_size=32, vision_frames=2, touch_frames=2)
    path = export_onnx(
        model,
        {"kwargs": {"img_size": 32, "vision_frames": 2, "touch_frames": 2}},
        tmp_path / "m.onnx",
    )
    assert onnx_parity(model, path, batch=2) < 1e-4


def test_a_video_shorter_than_one_window_is_an_error(trained, tmp_path):
    from tests.data.fixtures import write_video

    _, res, _ = trained
    write_video(tmp_path / "one.mp4", [128])
    from convitac.deploy.predict import Predictor, predict_videos

    with pytest.raises(DataError, match="one.mp4 has 1 frame.*needs 2"):
        predict_videos(
            Predictor.from_pretrained(res["run_dir"]), tmp_path / "one.mp4", tmp_path / "one.mp4"
        )


def test_a_pretraining_export_is_not_a_predictor(tmp_path):
    from convitac.engine.pretrain import pretrain

    cfg = build_config(
        None, {**TINY, "run.out_dir": str(tmp_path), "run.name": "ssl", "model.name": "test_ssvtp"}
    )
    res = pretrain(cfg)
    with pytest.raises(ValueError, match="no classifier: fit its probe"):
        convitac.Predictor.from_pretrained(res["run_dir"])


def test_runtimes_give_the_same_predictions_and_auto_takes_onnxruntime(trained, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    from convitac.deploy.predict import Predictor

    _, res, _ = trained
    export = tmp_path / "export"
    assert main(["export", str(res["run_dir"]), "--out", str(export)]) == 0
    torch_only = Predictor.from_pretrained(export)  # no model.onnx yet: auto is torch
    assert torch_only.runtime == "torch"
    with pytest.raises(UserError, match="needs an export with model.onnx"):
        Predictor.from_pretrained(export, runtime="onnxruntime")
    capsys.readouterr()
    assert main(["export", str(res["run_dir"]), "--out", str(export), "--format", "onnx"]) == 0
    assert "max |logit diff|" in capsys.readouterr().out  # the export checks its own parity
    assert (export / "model.onnx").is_file()
    auto = Predictor.from_pretrained(export)
    assert auto.runtime == "onnxruntime"
    rng = np.random.default_rng(0)
    v = rng.integers(0, 256, (5, 2, 3, 32, 32), dtype=np.uint8)
    t = rng.integers(0, 256, (5, 2, 3, 32, 32), dtype=np.uint8)
    from convitac.data.preprocess import model_inputs

    tv = model_inputs(torch_only.model, torch.from_numpy(v), "vision")
    tt = model_inputs(torch_only.model, torch.from_numpy(t), "touch")
    with torch.no_grad():
        ref = torch_only.logits(tv, tt)
    assert (auto.logits(tv, tt) - ref).abs().max() < 1e-4  # fp32 parity
    a = [p.label for p in torch_only.predict_batch(v, t)]
    assert a == [p.label for p in auto.predict_batch(v, t)]
    # int8 under both runtimes and bf16 under torch: run, and stay near the fp32 logits
    for runtime, precision in (("onnxruntime", "int8"), ("torch", "int8"), ("torch", "bf16")):
        p = Predictor.from_pretrained(export, runtime=runtime, precision=precision)
        with torch.no_grad():
            got = p.logits(tv, tt)
        assert got.shape == ref.shape and (got - ref).abs().max() < 0.5, (runtime, precision)
    assert (export / "model.int8.onnx").is_file()
    with pytest.raises(UserError, match="bf16 runs under torch only"):
        Predictor.from_pretrained(export, runtime="onnxruntime", precision="bf16")
    # a stream under onnxruntime runs whole windows, and predicts as the batch call does
    stream = auto.stream()
    assert not stream.cached
    preds = [stream.push(v[0, k].transpose(1, 2, 0), t[0, k].transpose(1, 2, 0)) for k in range(2)]
    assert preds[0] is None and preds[1].label == a[0]
    # the CLI says which runtime ran
    paths = []
    for name, arr in (("v0", v[0, 0]), ("v1", v[0, 1]), ("t0", t[0, 0]), ("t1", t[0, 1])):
        Image.fromarray(arr.transpose(1, 2, 0)).save(tmp_path / f"{name}.png")
        paths.append(str(tmp_path / f"{name}.png"))
    capsys.readouterr()
    assert main(["predict", str(export), "--vision", *paths[:2], "--touch", *paths[2:]]) == 0
    captured = capsys.readouterr()
    assert "runtime onnxruntime, fp32" in captured.err
    assert f" {auto.class_names[a[0]]} " in captured.out


def test_int8_of_a_weight_two_gemms_share(tmp_path):
    """A trained ConViTac's export had the frozen encoder's patch embedding as two Gemms on one
    reshaped weight; ONNX Runtime's quantiser then wrote a graph that failed to load ("Duplicate
    definition of name view_2_Transposed"). The same pattern, by hand: it must quantise, load,
    and compute what the fp32 graph computes, within int8 error."""
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    from convitac.deploy.predict import int8_onnx, unshare_gemm_weights

    rng = np.random.default_rng(0)
    inits = [
        numpy_helper.from_array(rng.normal(size=(4, 2, 4)).astype(np.float32), "W"),
        numpy_helper.from_array(np.array([4, 8], np.int64), "shape"),
        numpy_helper.from_array(np.zeros(4, np.float32), "b"),
        numpy_helper.from_array(rng.normal(size=(4, 4)).astype(np.float32), "M"),
    ]
    nodes = [
        helper.make_node("Reshape", ["W", "shape"], ["view"], name="reshape"),
        helper.make_node("Gemm", ["x1", "view", "b"], ["y1"], name="gemm1", transB=1),
        helper.make_node("Gemm", ["x2", "view", "b"], ["y2"], name="gemm2", transB=1),
        helper.make_node("Add", ["y1", "y2"], ["s"], name="add"),
        helper.make_node("MatMul", ["s", "M"], ["y"], name="matmul"),
    ]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 8]) for n in ("x1", "x2")]
    output = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 4])
    graph = helper.make_graph(nodes, "shared", inputs, [output], inits)
    path = tmp_path / "model.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    assert unshare_gemm_weights(onnx.load(str(path))) == ["gemm1", "gemm2"]
    q = int8_onnx(path)
    assert "MatMulInteger" in {n.op_type for n in onnx.load(str(q)).graph.node}  # still int8
    feed = {"x1": rng.normal(size=(3, 8)).astype(np.float32)}
    feed["x2"] = rng.normal(size=(3, 8)).astype(np.float32)
    want = ort.InferenceSession(str(path)).run(None, feed)[0]
    got = ort.InferenceSession(str(q)).run(None, feed)[0]
    assert np.abs(got - want).max() < 0.1 * np.abs(want).max()


def test_modality_reliance_rebuilds_the_run_and_gives_its_eval_json_numbers(
    trained, load_benchmark
):
    import json

    _, res, _ = trained
    mod = load_benchmark("modality_reliance")
    s = mod.scores(res["run_dir"], seed=0)
    # the run's own world, split and export: the true pairs give the recorded test accuracy
    assert s["true"] == pytest.approx(res["test"]["accuracy"], abs=1e-6)
    # and the swaps the numbers the run recorded in eval.json (the library function, seed 0)
    rel = json.loads((res["run_dir"] / "eval.json").read_text())["reliance"]
    for key in ("touch_swapped", "vision_swapped", "touch_mean", "vision_mean"):
        assert s[key] == pytest.approx(rel[key]["accuracy"], abs=1e-6)
