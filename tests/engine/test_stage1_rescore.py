"""benchmarks/stage1_rescore.py's resized encoder: the frames CEC's frozen E^c reads at
``model.cec_image_size``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
import torch.nn.functional as F

from convitac.models.cec import ContrastiveEmbeddingConditioning
from convitac.models.contrastive import create_contrastive_encoder

ROOT = Path(__file__).resolve().parents[2]


def _script():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(
        "stage1_rescore", ROOT / "benchmarks" / "stage1_rescore.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_resized_encoder_reads_frames_as_cec_feeds_them() -> None:
    torch.manual_seed(0)
    enc = create_contrastive_encoder("vit_micro", img_size=64).eval()
    x = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        full = enc.forward_tokens(x, "vision")
        cec = ContrastiveEmbeddingConditioning(enc, dim=32, num_heads=2, image_size=32)
        expected = cec.encode_frames(x, "vision")  # what Stage 2 reads with cec_image_size 32
        by_hand = enc.forward_tokens(
            F.interpolate(x, size=32, mode="bilinear", antialias=True, align_corners=False)
        )
        got = _script().resized(enc, 32).forward_tokens(x, "vision")  # patches enc in place
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(got, by_hand)
    assert not torch.allclose(got, full)  # the resize changes what the encoder sees
