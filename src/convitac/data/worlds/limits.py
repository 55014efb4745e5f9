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
