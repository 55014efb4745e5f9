"""The best accuracy a predictor can reach from what one modality observes, estimated from a
world's own scene sampler (never from a trained network).

For each modality a world names what it observes as a discrete *key* per scene (the touched
object's appearance class, the feel class, binned press depth, ...). The best rule maps each key
to its most frequent label. Read off the same scenes it is scored on, that plug-in maximum is
biased upwards, so the estimate is cross-fitted: the rule is read off one half of the scenes and
scored on the other, both ways, and averaged. Each column carries its own error (three binomial
standard errors of that column's estimate).
"""

from __future__ import annotations

import math

import torch


def majority_rule(key: torch.Tensor, y: torch.Tensor, num_keys: int) -> torch.Tensor:
    """(num_keys,) the most frequent label of each key (ties: the smaller label; unseen: -1)."""
    num_labels = int(y.max()) + 1
    counts = torch.zeros(num_keys * num_labels, dtype=torch.long)
    counts.index_add_(0, key * num_labels + y, torch.ones_like(key))
    counts = counts.view(num_keys, num_labels)
    rule = counts.argmax(1)
    rule[counts.sum(1) == 0] = -1
    return rule


def combine(*codes: torch.Tensor) -> torch.Tensor:
    """One integer key per scene from several integer observations (each >= 0)."""
    key = torch.zeros_like(codes[0])
    for c in codes:
        key = key * (int(c.max()) + 1) + c
    return torch.unique(key, return_inverse=True)[1]


def binned(x: torch.Tensor, bins: int, low: float, high: float) -> torch.Tensor:
    """A continuous observation as ``bins`` equal-width integer codes over ``[low, high]``."""
    return ((x - low) / (high - low) * bins).long().clamp_(0, bins - 1)


def cross_fitted(keys: dict[str, torch.Tensor], y: torch.Tensor) -> dict[str, float]:
    """Accuracy of the best rule per key, cross-fitted over two halves; plus ``error_<name>``."""
    n = len(y)
    half = torch.arange(n) % 2 == 0
    row: dict[str, float] = {}
    for name, key in keys.items():
        hits = 0
        for fit, score in ((half, ~half), (~half, half)):
            rule = majority_rule(key[fit], y[fit], int(key.max()) + 1)
            hits += int((rule[key[score]] == y[score]).sum())
        p = hits / n
        row[name] = p
        row[f"error_{name}"] = 3 * math.sqrt(max(p * (1 - p), 0.25 / n) / n)
    return row


# ---- what Stage 1 can align: the shared information and its ceiling ---------------------------
def entropy_bits(x: torch.Tensor) -> float:
    """Plug-in entropy (bits) of integer observations ``x``."""
    p = torch.bincount(torch.unique(x, return_inverse=True)[1]).double() / len(x)
    return abs(float(-(p * p.log2()).sum()))  # abs: no -0.0 for a constant


def mutual_information_bits(a: torch.Tensor, b: torch.Tensor) -> float:
    """Plug-in mutual information (bits) between integer observations ``a`` and ``b`` (biased
    upwards by about ``(#a values - 1)(#b values - 1) / (2 n ln 2)`` bits)."""
    return max(entropy_bits(a) + entropy_bits(b) - entropy_bits(combine(a, b)), 0.0)


def stage1_ceiling(shared: torch.Tensor, labels: torch.Tensor | None = None) -> dict[str, float]:
    """The best val alignment of an encoder that captures the shared content and nothing else.

    ``shared`` (N,) is each val pair's shared class (what both its frames determine); such an
    encoder gives every frame of one class the same embedding in both modalities, so it cannot
    rank a pair above the other pairs of its class. Over the val set as one batch of ``N`` pairs:

    - ``nt_xent``: the infimum of NT-Xent (any temperature): each anchor ties its positive with
      the ``2 n_s - 2`` other frames of its class, ``mean ln(2 n_s - 1)`` (chance ``ln(2N - 1)``);
    - ``top1``: cross-modal retrieval of the own pair, ties broken at random, ``mean 1 / n_s``;
    - ``label_top1`` (with ``labels``): retrieval of a frame with the same label,
      ``mean c_{s, y} / n_s`` (``c_{s, y}`` the pairs of class ``s`` and label ``y``).
    """
    n = len(shared)
    _, inv, counts = torch.unique(shared, return_inverse=True, return_counts=True)
    n_s = counts[inv].double()
    out = {
        "nt_xent": float(torch.log(2 * n_s - 1).mean()),
        "nt_xent_chance": math.log(max(2 * n - 1, 1)),
        "top1": float((1 / n_s).mean()),
        "top1_chance": 1.0 / n,
    }
    if labels is not None:
        joint = combine(inv, labels)
        _, jinv, jcounts = torch.unique(joint, return_inverse=True, return_counts=True)
        out["label_top1"] = float((jcounts[jinv].double() / n_s).mean())
        share = torch.bincount(torch.unique(labels, return_inverse=True)[1]).double() / n
        out["label_chance"] = float((share**2).sum())
    return out


def shares_nothing(chance: float, ceiling: float) -> bool:
    """Whether a ceiling is chance up to float rounding (a world whose modalities share nothing:
    two routes to the same chance differ by about 1e-8 in float32)."""
    return abs(chance - ceiling) <= 1e-6 * max(1.0, abs(chance))


def captured(value: float | None, chance: float, ceiling: float) -> float | None:
    """The share of the way from chance to the ceiling that ``value`` covers (``None`` when the
    ceiling is chance: nothing is shared, so nothing can be captured)."""
    if value is None or shares_nothing(chance, ceiling):
        return None
    return (chance - value) / (chance - ceiling)
