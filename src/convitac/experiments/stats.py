"""Paired statistics over seeds: mean, standard deviation, a t interval, wins out of K.

No SciPy: the two-sided 95% Student-t quantiles are tabulated for 1-30 degrees of freedom (to
four digits) and taken from the normal distribution beyond.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

_T975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)  # fmt: skip


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return _T975[df - 1] if df <= len(_T975) else 1.96


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``; 0 for a single value)."""
    n = len(values)
    if n == 0:
        raise ValueError("no values")
    m = sum(values) / n
    if n == 1:
        return m, 0.0
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))


@dataclass(frozen=True)
class Paired:
    """The paired comparison of a variant against a reference over K seeds."""

    k: int
    mean: float  # mean of the per-seed differences (variant - reference)
    std: float
    low: float  # 95% t interval of the mean difference (nan when k < 2)
    high: float
    wins: int  # seeds where the variant is ahead
    ties: int


def paired(variant: Sequence[float], reference: Sequence[float]) -> Paired:
    """Per-seed differences ``variant - reference`` summarised with a 95% t interval."""
    if len(variant) != len(reference) or not variant:
        raise ValueError("paired values need equal, non-zero lengths")
    diffs = [a - b for a, b in zip(variant, reference, strict=True)]
    m, s = mean_std(diffs)
    k = len(diffs)
    half = t_quantile_975(k - 1) * s / math.sqrt(k) if k > 1 else float("nan")
    return Paired(
        k=k,
        mean=m,
        std=s,
        low=m - half,
        high=m + half,
        wins=sum(d > 0 for d in diffs),
        ties=sum(d == 0 for d in diffs),
    )
