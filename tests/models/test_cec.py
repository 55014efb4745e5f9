import pytest
import torch

from convitac.models import create_contrastive_encoder
from convitac.models.cec import ContrastiveEmbeddingConditioning, CrossModalAttention


def test_sdpa_and_explicit_attention_agree_and_weights_are_returned():
    torch.manual_seed(0)
    attn = CrossModalAttention(32, 8, attn_impl="sdpa")
    x, ctx = torch.randn(2, 5, 32), torch.randn(2, 7, 32)
    fast = attn(x, ctx)
    attn.attn_impl = "math"
    slow, w = attn(x, ctx, return_attention=True)
    assert torch.allclose(fast, slow, atol=1e-5)
    assert w.shape == (2, 8, 5, 7)
    assert torch.allclose(w.sum(-1), torch.ones(2, 8, 5))


def test_reference_from_equations():
    """Eq. 5-7: softmax(Q K^T / sqrt(d)) V W_0 per head, written out by hand."""
    torch.manual_seed(1)
    attn = CrossModalAttention(16, 4, attn_impl="math")
    x, ctx = torch.randn(1, 3, 16), torch.randn(1, 6, 16)
    q = attn.q(x)
    k, v = attn.kv(ctx).split(16, -1)
    heads = []
    for h in range(4):
        sl = slice(4 * h, 4 * h + 4)
        a = torch.softmax(q[0, :, sl] @ k[0, :, sl].T / 2.0, -1)
        heads.append(a @ v[0, :, sl])
    expected = attn.proj(torch.cat(heads, -1))
    assert torch.allclose(attn(x, ctx)[0], expected, atol=1e-6)


def _cec(mode, residual=False):
    enc = create_contrastive_encoder("test_vit", img_size=32)
    return ContrastiveEmbeddingConditioning(
        enc, 32, 8, "both", mode, residual=residual, shared_proj=False
    )


def test_query_changes_the_attention_output_in_patch_mode():
    torch.manual_seed(0)
    cec = _cec("patch")
    fused = torch.randn(2, 16, 32)
    ids = cec.modality_ids(16, 16)
    tok1, tok2 = torch.randn(2, 32, 32), torch.randn(2, 32, 32)
    _, w1 = cec(fused, tok1, ids, return_attention=True)
    _, w2 = cec(fused, tok2, ids, return_attention=True)
    assert not torch.allclose(w1, w2)  # where the model looks depends on the query
    a1 = cec.attn(cec.norm_q(cec.query_proj["vision"](tok1)), cec.norm_kv(fused))
    a2 = cec.attn(cec.norm_q(cec.query_proj["vision"](tok2)), cec.norm_kv(fused))
    assert (a1 - a2).abs().max() > 1e-3  # the attention output itself, not only the residual


def test_pooled_mode_is_the_degenerate_length_one_attention():
    torch.manual_seed(0)
    cec = _cec("pooled")
    fused = torch.randn(2, 16, 32)
    ids = cec.modality_ids(2, 2)
    tok1, tok2 = torch.randn(2, 4, 32), torch.randn(2, 4, 32)
    _, w = cec(fused, tok1, ids, return_attention=True)
    assert torch.allclose(w, torch.ones_like(w))  # softmax over one key is always 1
    kv = cec.norm_kv(fused.mean(1, keepdim=True))
    a1 = cec.attn(cec.norm_q(cec.query_proj["vision"](tok1)), kv)
    a2 = cec.attn(cec.norm_q(cec.query_proj["vision"](tok2)), kv)
    assert torch.allclose(a1, a2, atol=1e-6)  # the query cannot change the attention output
    # Eq. 7 alone (no residual): the pooled form's output ignores the query entirely ...
    assert torch.allclose(cec(fused, tok1, ids), cec(fused, tok2, ids), atol=1e-6)
    # ... and the reference release's residual is the only way the query gets in.
    ref = _cec("pooled", residual=True)
    assert not torch.allclose(ref(fused, tok1, ids), ref(fused, tok2, ids))


def test_patch_mode_output_depends_on_the_query_without_a_residual():
    torch.manual_seed(0)
    cec = _cec("patch")
    fused = torch.randn(2, 16, 32)
    ids = cec.modality_ids(16, 16)
    out1 = cec(fused, torch.randn(2, 32, 32), ids)
    out2 = cec(fused, torch.randn(2, 32, 32), ids)
    assert (out1 - out2).abs().max() > 1e-4  # information enters through the attention weights


def test_encoder_is_frozen_and_stays_in_eval():
    cec = _cec("patch")
    cec.train()
    assert not cec.encoder.training and cec.training
    assert not any(p.requires_grad for p in cec.encoder.parameters())


def test_bad_arguments():
    enc = create_contrastive_encoder("test_vit", img_size=32)
    with pytest.raises(ValueError, match="conditioning must be one of"):
        ContrastiveEmbeddingConditioning(enc, 32, conditioning="none")
    with pytest.raises(ValueError, match="cec_tokens must be one of"):
        ContrastiveEmbeddingConditioning(enc, 32, cec_tokens="cls")
    with pytest.raises(ValueError, match="not divisible"):
        CrossModalAttention(30, 8)
