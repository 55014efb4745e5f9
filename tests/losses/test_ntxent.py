import math
import os

import pytest
import torch
import torch.nn.functional as F

from convitac.losses.ntxent import NTXentLoss


def reference_ntxent(z0, z1, tau):
    """Eq. 3-4 written as loops: 2B embeddings, positive i <-> i+B, diagonal left out."""
    z = F.normalize(torch.cat([z0, z1]).double(), dim=1)
    n = z.shape[0]
    b = n // 2
    total = 0.0
    for i in range(n):
        j = i + b if i < b else i - b
        num = math.exp(float(z[i] @ z[j]) / tau)
        den = sum(math.exp(float(z[i] @ z[k]) / tau) for k in range(n) if k != i)
        total += -math.log(num / den)
    return total / n


@pytest.mark.parametrize("tau", [0.07, 0.1, 0.5])
def test_matches_the_equations(tau):
    g = torch.Generator().manual_seed(0)
    z0, z1 = torch.randn(6, 5, generator=g), torch.randn(6, 5, generator=g)
    assert NTXentLoss(tau)(z0, z1).item() == pytest.approx(reference_ntxent(z0, z1, tau), rel=1e-5)


def test_closed_form_for_perfect_pairs():
    b, tau = 4, 0.2
    e = torch.eye(8)[:b]  # orthonormal, each vision embedding equals its touch embedding
    expected = math.log(1 + (2 * b - 2) * math.exp(-1 / tau))
    assert NTXentLoss(tau)(e, e.clone()).item() == pytest.approx(expected, rel=1e-6)


def test_symmetric_in_modalities_and_scale_invariant():
    z0, z1 = torch.randn(5, 7), torch.randn(5, 7)
    loss = NTXentLoss(0.1)
    assert loss(z0, z1).item() == pytest.approx(loss(z1, z0).item(), rel=1e-6)
    assert loss(3 * z0, 0.5 * z1).item() == pytest.approx(loss(z0, z1).item(), rel=1e-5)


def test_parity_with_lightly():
    lightly_loss = pytest.importorskip("lightly.loss")
    z0, z1 = torch.randn(16, 8), torch.randn(16, 8)
    ours = NTXentLoss(0.15)(z0, z1)
    theirs = lightly_loss.NTXentLoss(temperature=0.15)(z0, z1)
    assert ours.item() == pytest.approx(theirs.item(), rel=1e-5)


def test_errors():
    with pytest.raises(ValueError, match="temperature must be > 0"):
        NTXentLoss(0)
    with pytest.raises(ValueError, match="expected two"):
        NTXentLoss()(torch.randn(3, 4), torch.randn(2, 4))


def _worker(rank, world, port, z0, z1, out):
    import torch.distributed as dist

    torch.set_num_threads(1)  # a forked child keeps none of the parent's OpenMP pool
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    b = z0.shape[0] // world
    a0 = z0[rank * b : (rank + 1) * b].clone().requires_grad_(True)
    a1 = z1[rank * b : (rank + 1) * b].clone().requires_grad_(True)
    loss = NTXentLoss(0.2, gather_distributed=True)(a0, a1)
    loss.backward()
    out[rank] = torch.cat([loss.detach().view(1), a0.grad.flatten(), a1.grad.flatten()])
    dist.destroy_process_group()


def test_gathered_loss_equals_the_global_batch_loss():
    import socket

    import torch.multiprocessing as mp

    z0, z1 = torch.randn(8, 6), torch.randn(8, 6)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    manager = mp.Manager()
    out = manager.dict()
    # forked, not spawned: the workers start with torch already imported (seconds less), and
    # touch nothing but gloo and this tiny loss
    mp.start_processes(
        _worker, args=(2, port, z0, z1, out), nprocs=2, join=True, start_method="fork"
    )
    g0, g1 = z0.clone().requires_grad_(True), z1.clone().requires_grad_(True)
    full = NTXentLoss(0.2)(g0, g1)
    full.backward()
    local = torch.stack([out[0][0], out[1][0]])
    assert local.mean().item() == pytest.approx(full.item(), rel=1e-5)
    # each rank's gradient is its slice of the global gradient, scaled by the world size
    grads = [out[r][1:].view(2, 4, 6) for r in range(2)]
    assert torch.allclose(torch.cat([g[0] for g in grads]) / 2, g0.grad, atol=1e-6)
    assert torch.allclose(torch.cat([g[1] for g in grads]) / 2, g1.grad, atol=1e-6)
