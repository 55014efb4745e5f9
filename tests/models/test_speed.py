"""Issue 12's options change speed, never numbers: attention kernels, fused AdamW, compile,
cached E^c tokens, CEC's cheap settings (checked against their definition), the streaming ring
buffer (against the windowed model), batch-level loader workers, pretrained ViT weights."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from convitac.models import create_contrastive_encoder, create_model
from convitac.models.speed import attention_kernel, set_attention

KW = dict(num_classes=5, img_size=32, vision_frames=3, touch_frames=3)


def _inputs(b=2, n=3, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, size, size, generator=g), torch.randn(
        b, n, 3, size, size, generator=g
    )


def _model(**kw):
    torch.manual_seed(0)
    return create_model(
        "test_convitac", **{**KW, "conditioning_source": "random_frozen", **kw}
    ).eval()


def test_auto_attention_is_math_only_for_cpu_bf16_training():
    assert attention_kernel("auto", "cpu", torch.bfloat16, training=True) == "math"
    assert attention_kernel("auto", "cpu", torch.bfloat16, training=False) == "sdpa"
    assert attention_kernel("auto", "cpu", None, training=True) == "sdpa"
    assert attention_kernel("auto", "cuda", torch.bfloat16, training=True) == "sdpa"
    assert attention_kernel("math", "cuda", None, training=False) == "math"
    with pytest.raises(ValueError, match="--run.attention must be one of"):
        attention_kernel("flash", "cpu", None, True)


def test_attention_kernels_give_the_same_outputs_and_gradients():
    v, t = _inputs()
    outs, grads = [], []
    for kernel in ("sdpa", "math"):
        model = _model()
        assert set_attention(model, kernel) >= 3  # two ViT blocks + CEC + E^c's block
        out = model(v, t)
        out.sum().backward()
        outs.append(out.detach())
        grads.append(model.vision_encoder.frames.vit.blocks[0].attn.qkv.weight.grad.clone())
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-6)


def test_fused_adamw_makes_the_same_update_as_the_default():
    from convitac.engine.loop import build_optimizer

    v, t = _inputs()
    y = torch.tensor([1, 3])
    states = []
    for fused in (True, False):
        model = _model(conditioning="none").train()
        params = [p for p in model.parameters() if p.requires_grad]
        if fused:
            opt = build_optimizer(params, "adamw", 1e-3, 0.05)
        else:
            decay = [p for p in params if p.ndim >= 2]
            rest = [p for p in params if p.ndim < 2]
            opt = torch.optim.AdamW(
                [{"params": decay, "weight_decay": 0.05}, {"params": rest, "weight_decay": 0.0}],
                lr=1e-3,
            )
        for _ in range(3):
            opt.zero_grad()
            F.cross_entropy(model(v, t), y).backward()
            opt.step()
        states.append({k: x.detach().clone() for k, x in model.state_dict().items()})
    for k in states[0]:
        torch.testing.assert_close(states[0][k], states[1][k], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_compile_gives_the_same_outputs():
    from convitac.models.speed import maybe_compile

    v, t = _inputs()
    model = _model()
    eager = model(v, t)
    compiled = maybe_compile(_model(), True)
    torch.testing.assert_close(compiled(v, t), eager, rtol=1e-4, atol=1e-4)
    assert set(compiled.state_dict()) == set(model.state_dict())  # keys unchanged


def test_cached_tokens_give_the_same_outputs():
    v, t = _inputs()
    model = _model()
    torch.testing.assert_close(model(v, t, model.contrastive_tokens(v, t)), model(v, t))


# ---- CEC's cheap settings, against their definitions ---------------------------------------------
def test_cec_frames_conditions_on_the_last_k_frames_only():
    v, t = _inputs()
    full, last = _model(), _model(cec_frames=1)
    enc = last.cec.encoder
    tokens = last.contrastive_tokens(v, t)
    want = torch.cat([enc.forward_tokens(v[:, -1]), enc.forward_tokens(t[:, -1])], 1)
    torch.testing.assert_close(tokens, want)
    assert tokens.shape[1] * 3 == full.contrastive_tokens(v, t).shape[1]
    assert last(v, t).shape == (2, 5)
    # the first frames do not matter to E^c any more (they still reach the trainable ViTs)
    v2 = v.clone()
    v2[:, 0] += 1.0
    torch.testing.assert_close(last.contrastive_tokens(v2, t), tokens)
    learned = create_model("test_convitac", **KW, conditioning_source="learned", cec_frames=2)
    assert learned.cec.queries.shape[0] == 2 * 16 + 2 * 16


def test_cec_image_size_runs_e_c_on_resized_frames_with_resampled_positions():
    v, t = _inputs()
    enc = create_contrastive_encoder("test_vit", img_size=32)
    x = v[:, 0]
    # the resampling path at the native size is the encoder's own forward
    feats, grid = enc._features_at(x, enc.backbone)
    torch.testing.assert_close(feats, enc.backbone.forward_features(x), rtol=1e-5, atol=1e-5)
    assert grid == 4
    small = _model(cec_image_size=16)
    tok = small.contrastive_tokens(v, t)
    resized = F.interpolate(x, size=16, mode="bilinear", antialias=True, align_corners=False)
    torch.testing.assert_close(tok[:, :16], small.cec.encoder.forward_tokens(resized))
    assert tok.shape == _model().contrastive_tokens(v, t).shape  # same 16 tokens per frame
    assert small(v, t).shape == (2, 5)
    with pytest.raises(
        ValueError, match="cec_image_size 20 is not a multiple of the contrastive encoder's 8 px"
    ):
        _model(
            cec_image_size=20
        )  # refused when the model is built, before any run directory exists


# ---- streaming: a ring buffer of per-frame tokens equals the windowed model ------------------------
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"conditioning": "none"},
        {"conditioning": "touch", "cec_frames": 2},
        {"conditioning_source": "learned"},
        {"cec_image_size": 16, "fusion": "sws"},
    ],
    ids=["both", "none", "touch-last2", "learned", "lowres-sws"],
)
def test_streaming_with_cached_tokens_equals_the_windowed_model(kw):
    from convitac.deploy.predict import Predictor
    from convitac.engine.train import input_spec

    model = _model(**kw)
    spec = {"kwargs": KW, "input": input_spec(KW), "num_classes": 5}
    p = Predictor(model, spec)
    frames = np.random.default_rng(0).integers(0, 256, (8, 2, 32, 32, 3), dtype=np.uint8)
    streams = {c: p.stream(stride=2, cache=c) for c in (True, False)}
    assert streams[True].cached and not streams[False].cached
    for i in range(len(frames)):
        got = {c: s.push(frames[i, 0], frames[i, 1]) for c, s in streams.items()}
        assert (got[True] is None) == (got[False] is None) == (i < 2 or (i - 2) % 2 == 1)
        if got[True] is not None:
            a = dict(got[True].top)
            b = dict(got[False].top)
            assert got[True].label == got[False].label and a.keys() == b.keys()
            np.testing.assert_allclose(list(a.values()), list(b.values()), rtol=1e-5, atol=1e-6)
            # and both equal the model on the window, computed directly
            direct = p(frames[i - 2 : i + 1, 0], frames[i - 2 : i + 1, 1])
            assert direct.label == got[True].label
            np.testing.assert_allclose(
                direct.probability, got[True].probability, rtol=1e-5, atol=1e-6
            )


# ---- loader workers read whole batches -----------------------------------------------------------
def test_loader_workers_yield_the_same_batches_as_the_main_process():
    from convitac.data.loader import BatchLoader
    from convitac.data.sample import ArrayDataset

    rng = np.random.default_rng(0)
    ds = ArrayDataset(
        vision=rng.integers(0, 256, (20, 2, 3, 8, 8), dtype=np.uint8),
        touch=rng.integers(0, 256, (20, 2, 3, 8, 8), dtype=np.uint8),
        labels={"material": np.arange(20) % 4},
    )
    batches = {}
    for workers in (0, 2):
        loader = BatchLoader(ds, 6, shuffle=True, drop_last=True, seed=3, num_workers=workers)
        loader.set_epoch(1)
        batches[workers] = list(loader)
    assert len(batches[0]) == len(batches[2]) == 3
    for a, b in zip(batches[0], batches[2], strict=True):
        assert torch.equal(a["vision"], b["vision"]) and torch.equal(a["index"], b["index"])
        assert torch.equal(a["labels"]["material"], b["labels"]["material"])


# ---- pretrained ViT weights in the published layouts ---------------------------------------------
def _timm_vit_file(tmp_path, name="vit_small_patch16_224", **kw):
    import timm

    torch.manual_seed(1)
    net = timm.create_model(name, pretrained=False, **kw)  # class token, 1 + 14*14 positions
    path = tmp_path / f"{name}.pth"
    torch.save(net.state_dict(), path)
    return path, net.state_dict()


def test_a_timm_imagenet_vit_s16_file_initialises_convitac_encoders(tmp_path):
    from convitac.models.encoders import FrameEncoder

    path, state = _timm_vit_file(tmp_path)
    assert state["pos_embed"].shape == (1, 197, 384) and "head.weight" in state
    enc = FrameEncoder(224, 16, 384, 12, 6, weights=str(path))
    own = enc.vit.state_dict()
    assert torch.equal(own["blocks.11.mlp.fc2.weight"], state["blocks.11.mlp.fc2.weight"])
    assert torch.equal(own["pos_embed"], state["pos_embed"][:, 1:])  # patch rows, class row gone
    report = enc.weights_report
    assert "cls_token" in report["dropped"] and "head.weight" in report["dropped"]
    assert len(report["sha256"]) == 64 and report["pos_embed_resampled"] is None
    model = create_model(
        "convitac_small", num_classes=3, img_size=64, vision_frames=1, touch_frames=1,
        conditioning="none", vision_weights=str(path),
    )  # fmt: skip
    rep = model.weights_report()
    assert rep["vision_encoder"]["pos_embed_resampled"] == "(1, 196, 384) -> (1, 16, 384)"
    assert rep["touch_encoder"] == {"init": "random"}


def test_a_dino_vit_s16_release_initialises_convitac_encoders(tmp_path):
    from convitac.models.encoders import FrameEncoder

    path, state = _timm_vit_file(tmp_path, num_classes=0)  # DINO's release: no head
    enc = FrameEncoder(224, 16, 384, 12, 6, weights=str(path))
    assert torch.equal(
        enc.vit.state_dict()["blocks.0.attn.qkv.weight"], state["blocks.0.attn.qkv.weight"]
    )
    with pytest.raises(ValueError, match="do not fit"):  # ViT-Ti widths: refused, not guessed
        FrameEncoder(224, 16, 192, 12, 3, weights=str(path))


def test_a_training_run_records_the_encoder_weights_file_and_hash(tmp_path):
    import json

    from convitac.config import build_config
    from convitac.engine.train import train
    from tests.engine.test_engine import TINY

    # test_convitac's ViT layout (patch 8, width 32, depth 1) as timm would save it
    path, _ = _timm_vit_file(
        tmp_path, "vit_tiny_patch16_224", img_size=32, patch_size=8, embed_dim=32, depth=1,
        num_heads=2,
    )  # fmt: skip
    cfg = build_config(None, {**TINY, "run.out_dir": str(tmp_path), "run.name": "w",
                              "model.conditioning": "none", "train.epochs": 1,
                              "model.vision_weights": str(path)})  # fmt: skip
    res = train(cfg)
    report = json.loads((res["run_dir"] / "weights.json").read_text())
    assert report["vision_encoder"]["file"].endswith("vit_tiny_patch16_224.pth")
    assert len(report["vision_encoder"]["sha256"]) == 64
    assert report["touch_encoder"] == {"init": "random"}


def test_the_patch_embedding_as_a_matmul_equals_the_convolution():
    from convitac.models.speed import set_patch_embed

    v, t = _inputs()
    model = _model()
    ref = model(v, t)
    keys = set(model.state_dict())
    assert set_patch_embed(model, "matmul") == 3  # both ViTs and E^c
    torch.testing.assert_close(model(v, t), ref, rtol=1e-5, atol=1e-5)
    assert set(model.state_dict()) == keys
    assert set_patch_embed(model, "conv") == 3
    torch.testing.assert_close(model(v, t), ref)


def test_the_gpu_path_picks_bf16_or_fp16_with_a_scaler_and_sdpa(monkeypatch):
    from convitac.config import RunConfig
    from convitac.engine.loop import resolve_precision

    run = RunConfig()
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision(run, "cuda") == "bf16-mixed"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision(run, "cuda") == "16-mixed"  # Fabric adds the gradient scaler
    for dtype in (torch.bfloat16, torch.float16):
        assert attention_kernel("auto", "cuda", dtype, training=True) == "sdpa"


@pytest.mark.slow
def test_the_paper_scale_benchmark_runs_in_its_quick_form():
    import subprocess
    import sys
    from pathlib import Path

    from convitac.engine.loop import cpu_has_bf16

    # bf16 where the CPU has bf16 units; without them bf16 is emulated and this took > 10 min
    precision = "bf16" if cpu_has_bf16() else "fp32"
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_paper_scale.py"
    out = subprocess.run(
        [sys.executable, str(script), "--quick", "--reps", "1", "--batch", "4", "--precision",
         precision, "--cec-reps", "1", "--stream-frames", "2", "--sections", "speed", "cec",
         "stream", "profile"],
        capture_output=True, text=True, timeout=600, check=True,
    ).stdout  # fmt: skip
    assert f"| train | {precision} | 4 | ours | yes |" in out
    assert "CEC overhead (paired median)" in out
    assert "ring buffer ms/prediction" in out
    assert "Bounds on ours / bare, no CEC" in out and "Bounds on ours / bare, CEC" in out


def test_the_profile_splits_a_step_into_matrix_work_elementwise_work_and_the_optimizer(
    load_benchmark,
):
    bench = load_benchmark("bench_paper_scale")
    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.Linear(32, 64), torch.nn.GELU(), torch.nn.LayerNorm(64), torch.nn.Linear(64, 4)
    )
    # the for-loop AdamW: its ops are plain muls and adds, found only by being under step()
    opt = torch.optim.AdamW(model.parameters(), foreach=False, fused=False)
    x = torch.randn(16, 32)

    def step():
        loss = model(x).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    wall, cats, ops = bench.profiled_step(step)
    assert wall > 0
    assert cats[bench.MATRIX] > 0 and cats["GELU forward + backward"] > 0
    assert cats["LayerNorm forward + backward"] > 0
    own_ranges = sum(sec for name, sec in ops if name.startswith("Optimizer."))
    assert cats[bench.OPTIMIZER] > own_ranges  # the muls and adds under step() count as its own
    assert sum(cats.values()) == pytest.approx(sum(sec for _, sec in ops))
    assert bench.categorise("aten::addmm") == bench.MATRIX
    assert bench.categorise("aten::_scaled_dot_product_flash_attention_for_cpu_backward") == (
        bench.MATRIX
    )
    assert bench.categorise("aten::_to_copy") == "dtype casts (copy_, to)"
    assert bench.categorise("aten::native_layer_norm_backward") == "LayerNorm forward + backward"
    assert bench.categorise("aten::nonsense") == "other"
