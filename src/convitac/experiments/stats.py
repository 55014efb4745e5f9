"""Paired statistics over seeds: mean, standard deviation, a t interval, a t test, W/T/L, Holm.

A comparison of a variant against a reference is the per-seed difference ``variant - reference``
over K seeds: its mean, a 95% Student-t interval (exact quantiles at any degrees of freedom), the
two-sided paired t-test p-value, and wins / ties / losses. A table of several comparisons against
one reference is a family: :func:`holm` adjusts its p-values (Holm's step-down, which controls the
family-wise error rate without assuming the tests independent) and the reports print both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from scipy import stats as _scipy

# A run whose best val epoch lies in the first tenth of the epochs it ran did not train: its
# checkpoint is (close to) the initialisation, so it is marked wherever results are shown.
UNTRAINED_SHARE = 0.1


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom (exact, any ``df``)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return float(_scipy.t.ppf(0.975, df))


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
    losses: int
    p: float  # two-sided paired t-test p-value (nan when k < 2; 1 when every difference is 0)

    @property
    def wtl(self) -> str:
        """``W/T/L`` over the K seeds."""
        return f"{self.wins}/{self.ties}/{self.losses}"


def paired(variant: Sequence[float], reference: Sequence[float]) -> Paired:
    """Per-seed differences ``variant - reference`` summarised with a 95% t interval and test."""
    if len(variant) != len(reference) or not variant:
        raise ValueError("paired values need equal, non-zero lengths")
    diffs = [a - b for a, b in zip(variant, reference, strict=True)]
    m, s = mean_std(diffs)
    k = len(diffs)
    if k < 2:
        half, p = float("nan"), float("nan")
    else:
        half = t_quantile_975(k - 1) * s / math.sqrt(k)
        if s == 0:
            p = 1.0 if m == 0 else 0.0
        else:
            p = float(2 * _scipy.t.sf(abs(m) / (s / math.sqrt(k)), k - 1))
    return Paired(
        k=k,
        mean=m,
        std=s,
        low=m - half,
        high=m + half,
        wins=sum(d > 0 for d in diffs),
        ties=sum(d == 0 for d in diffs),
        losses=sum(d < 0 for d in diffs),
        p=p,
    )


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-adjusted p-values, in the input order (nan stays nan and is not counted).

    Sorted ascending, the i-th of m p-values (from 0) is multiplied by ``m - i``; the running
    maximum keeps the adjusted values monotone; each is capped at 1.
    """
    valid = [(p, i) for i, p in enumerate(pvalues) if not math.isnan(p)]
    m = len(valid)
    out = [float("nan")] * len(pvalues)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(valid)):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


def not_trained(best_epoch: object, epochs_run: object) -> bool:
    """Whether a cell's best epoch (0-based) falls in the first :data:`UNTRAINED_SHARE` of the
    epochs it ran (``False`` when either is unknown, e.g. a result from before they were kept)."""
    if best_epoch in (None, "") or epochs_run in (None, ""):
        return False
    return float(best_epoch) < UNTRAINED_SHARE * float(epochs_run)  # type: ignore[arg-type]


def holm_threshold(k: int, m: int, alpha: float = 0.05, step: int = 1) -> float:
    """The |t| a paired comparison over ``k`` seeds needs at Holm's ``step`` in a family of ``m``
    at level ``alpha``: the ``step``-th smallest p is compared with ``alpha / (m - step + 1)``,
    i.e. |t| above the ``1 - alpha / (2 (m - step + 1))`` quantile of Student's t with ``k - 1``
    degrees of freedom (``inf`` when ``k < 2``: one seed has no test).

    Step 1 (the default) is the bar a comparison clears whatever the rest of the family does; a
    later step's bar is lower, down to the plain ``1 - alpha / 2`` quantile at step ``m``, but it
    applies only once every comparison with a smaller p has passed."""
    if k < 2 or m < 1:
        return math.inf
    if not 1 <= step <= m:
        raise ValueError(f"Holm step must be in 1..{m}, got {step}")
    return float(_scipy.t.ppf(1 - alpha / (2 * (m - step + 1)), k - 1))


def stage1_untrained(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The cells among ``rows`` whose Stage-1 encoder did not train (``stage1_not_trained``):
    ``{"n", "of", "losses", "chance", "p"}`` (their encoders' val NT-Xent, its chance and, where
    the row has it, the permutation p), or ``None``."""
    bad = [r for r in rows if str(r.get("stage1_not_trained", "")).lower() in ("1", "true")]
    if not bad:
        return None
    ps = [
        float(r["stage1_val_perm_p"]) for r in bad if r.get("stage1_val_perm_p") not in (None, "")
    ]
    return {
        "n": len(bad),
        "of": len(rows),
        "losses": sorted({round(float(r["stage1_val_nt_xent"]), 2) for r in bad}),
        "chance": float(bad[0]["stage1_val_nt_xent_chance"]),
        "p": sorted({round(x, 3) for x in ps}),
    }


def stage1_warning(info: Mapping[str, Any] | None) -> list[str]:
    """Markdown lines for :func:`stage1_untrained`'s count (none when every encoder trained)."""
    if not info:
        return []
    from convitac.engine.pretrain import STAGE1_ALPHA

    losses = ", ".join(f"{x:.2f}" for x in info["losses"])
    why = (
        f"val pairs not told apart from shuffled pairings, permutation p "
        f"{', '.join(f'{x:.3f}' for x in info['p'])} > {STAGE1_ALPHA}"
        if info.get("p")
        else "marked by the share-of-chance rule of the code that made them (before the "
        "permutation test)"
    )
    return [
        f"**{info['n']} of {info['of']} cells condition on a Stage-1 encoder that did not train** "
        f"({why}; val NT-Xent {losses}, chance {info['chance']:.2f}): their CEC conditions on no "
        "cross-modal alignment that holds on held-out objects.",
        "",
    ]


def stage1_scores(row: Mapping[str, Any]) -> dict[str, float | None]:
    """One cell's Stage-1 columns as numbers (``None`` where absent; a CSV gives ``""``):
    ``p`` (permutation), ``nt_xent`` and ``label`` (the captured shares of the ceiling), ``below``
    (the val NT-Xent's share below chance). A label share only beside an NT-Xent one: where the
    world shares nothing both ceilings are chance, and rows stored before that was caught carry a
    label "share" of two rounding errors."""

    def num(k: str) -> float | None:
        v = row.get(k)
        return None if v in (None, "") else float(v)

    nt, chance, share = (
        num("stage1_val_nt_xent"),
        num("stage1_val_nt_xent_chance"),
        num("stage1_val_captured"),
    )
    return {
        "p": num("stage1_val_perm_p"),
        "nt_xent": share,
        "label": num("stage1_val_label_captured") if share is not None else None,
        "below": 1 - nt / chance if nt is not None and chance else None,
    }


def stage1_alignment(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """A Markdown line on the Stage-1 encoders ``rows`` condition on: how many pass the
    permutation test and the share of their world's ceiling they capture (none without them)."""
    seen: dict[tuple[Any, ...], Mapping[str, Any]] = {}
    for r in rows:
        if r.get("stage1_val_perm_p") not in (None, ""):
            key = (r.get("stage1_val_nt_xent"), r.get("seed"))  # one encoder, several cells
            seen.setdefault(key, r)
    if not seen:
        return []
    from convitac.engine.pretrain import stage1_not_trained

    enc = list(seen.values())
    ok = sum(not stage1_not_trained(r["stage1_val_perm_p"]) for r in enc)
    scores = [stage1_scores(r) for r in enc]
    shares = [x["nt_xent"] for x in scores if x["nt_xent"] is not None]
    labels = [x["label"] for x in scores if x["label"] is not None]
    below = [x["below"] for x in scores if x["below"] is not None]
    line = (
        f"Stage 1 on val ({len(enc)} encoders): {ok} of {len(enc)} align held-out pairs beyond "
        "shuffled pairings (permutation p <= 0.01)"
    )
    if below:
        line += (
            f"; val NT-Xent {sum(below) / len(below):.1%} below chance (range {min(below):.1%} to "
            f"{max(below):.1%})"
        )
    if shares:
        line += (
            f"; share of the world's ceiling captured (NT-Xent): mean {sum(shares) / len(shares):.0%}, "
            f"range {min(shares):.0%} to {max(shares):.0%}"
        )
    if labels:
        line += (
            f"; of the same-label top-1's: mean {sum(labels) / len(labels):.0%}, range "
            f"{min(labels):.0%} to {max(labels):.0%}"
        )
    if any(x >= 1.005 for x in shares):  # printed above 100%
        line += (
            " (an NT-Xent share above 100% pairs frames on what both show of the one press too, "
            "which the ceiling of shared label content does not count"
            + ("; the same-label share is the part about the label)" if labels else ")")
        )
    taught = sum(bool(r.get("stage1_transductive")) for r in enc)
    if taught:
        line += (
            f". **Transductive:** {taught} of {len(enc)} encoders were pretrained on the val and "
            "test pairs too (`contrastive.transductive`, the paper's protocol; labels unread): "
            "their val score is on pairs they trained on, and the cells that use them are not an "
            "inductive result"
        )
    return [line + ".", ""]
