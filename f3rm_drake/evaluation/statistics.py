"""Confidence intervals of success counts and the paired test of two runs (scipy, no Drake)."""

from __future__ import annotations

from scipy import stats


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (``trials`` 0: the whole range, (0, 1))."""
    if trials == 0:
        return 0.0, 1.0
    interval = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(interval.low), float(interval.high)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of paired outcomes: ``b`` trials only A succeeded in, ``c`` only B;
    min(1, 2 P(X <= min(b, c))) with X ~ Bin(b + c, 1/2) (no discordant pair: 1)."""
    if b + c == 0:
        return 1.0
    return min(1.0, 2.0 * float(stats.binom.cdf(min(b, c), b + c, 0.5)))
