"""CEC's controls: learned queries, a random frozen encoder, and paired initialisation."""

import pytest
import torch

from convitac.models import create_contrastive_encoder, create_model

VARIANTS = [
    dict(conditioning="none"),
    dict(conditioning="both", conditioning_source="stage1"),
    dict(conditioning="both", conditioning_source="random_frozen"),
    dict(conditioning="both", conditioning_source="learned"),
    dict(conditioning="vision", fusion="sws"),
]


def test_shared_parts_start_identical_across_variants_under_one_seed():
    states = []
    for kw in VARIANTS:
        torch.manual_seed(0)
        m = create_model("test_convitac", num_classes=8, **kw)
        states.append({**m.vision_encoder.state_dict(), **m.touch_encoder.state_dict()})
    for s in states[1:]:
        assert s.keys() == states[0].keys()
        assert all(torch.equal(s[k], states[0][k]) for k in s)
    torch.manual_seed(1)
    other = create_model("test_convitac", num_classes=8)
    assert not torch.equal(
        other.vision_encoder.state_dict()["proj.weight"], states[0]["proj.weight"]
    )


def test_passing_an_encoder_does_not_change_the_model_init():
    torch.manual_seed(5)
    enc = create_contrastive_encoder("test_vit", img_size=32)
    torch.manual_seed(0)
    a = create_model("test_convitac", num_classes=8, contrastive_encoder=enc)
    torch.manual_seed(0)
    b = create_model("test_convitac", num_classes=8, conditioning="none")
    assert torch.equal(a.vision_encoder.proj.weight, b.vision_encoder.proj.weight)


def test_learned_queries_match_the_encoder_token_count_and_get_gradients():
    torch.manual_seed(0)
    cec = create_model("test_convitac", num_classes=4, vision_frames=2, touch_frames=2)
    learned = create_model(
        "test_convitac",
        num_classes=4,
        vision_frames=2,
        touch_frames=2,
        conditioning_source="learned",
    )
    v, t = torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32)
    assert learned.cec.queries.shape[0] == cec.contrastive_tokens(v, t).shape[1]
    assert learned.contrastive_tokens(v, t) is None  # nothing to cache
    learned(v, t).sum().backward()
    assert learned.cec.queries.grad is not None and learned.cec.queries.grad.abs().sum() > 0
    for part in ("vision_encoder", "touch_encoder", "fusion", "head"):
        grads = [p.grad for p in getattr(learned, part).parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads), part


def test_query_changes_the_output_of_the_whole_model():
    torch.manual_seed(0)
    m = create_model("test_convitac", num_classes=4, vision_frames=2, touch_frames=2).eval()
    v, t = torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32)
    tok = m.contrastive_tokens(v, t)
    with torch.no_grad():
        assert (m(v, t, tok) - m(v, t, torch.randn_like(tok))).abs().max() > 1e-4
        assert torch.allclose(m(v, t, tok), m(v, t), atol=1e-5)  # cached tokens = on the fly


def test_bad_source_is_rejected():
    with pytest.raises(ValueError, match="conditioning_source must be one of"):
        create_model("test_convitac", conditioning_source="imagenet")
