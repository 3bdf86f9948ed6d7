"""Rare-event figures of the accuracy study: breach probability with a Wilson interval, and the
placements a stated precision needs.

Wilson's score interval (E. B. Wilson, J. Am. Stat. Assoc. 1927;22:209-212) keeps its coverage
near zero events, where the normal (Wald) interval collapses to [0, 0]; scipy computes it
(``scipy.stats.binomtest(...).proportion_ci(method="wilson")``). The sample size a precision
needs is found by inverting the interval's half-width (scipy's ``brentq``).
"""

from __future__ import annotations

import math

from scipy import optimize, stats

CONFIDENCE = 0.95
RELATIVE_PRECISION = 0.25  # the interval's half-width as a fraction of the breach rate
BOUND_WITHOUT_EVENTS = 0.01  # with no breach seen: placements to show the rate below this


def wilson_interval(
    events: int, trials: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Wilson score interval (low, high) of a binomial proportion; (0, 1) with no trials."""
    if trials <= 0:
        return 0.0, 1.0
    ci = stats.binomtest(events, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def wilson_half_width(p: float, n: float, confidence: float = CONFIDENCE) -> float:
    """Half-width of the Wilson interval at proportion ``p`` after ``n`` trials (Wilson 1927,
    eq. of the score interval: z / (1 + z^2/n) * sqrt(p (1-p) / n + z^2 / (4 n^2)))."""
    z = stats.norm.ppf(0.5 + 0.5 * confidence)
    return z / (1.0 + z * z / n) * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))


def placements_needed(
    p: float, relative: float = RELATIVE_PRECISION, confidence: float = CONFIDENCE
) -> int:
    """Placements for the Wilson interval's half-width to be ``relative * p``; with ``p == 0``,
    placements for the upper bound with no event to fall to ``BOUND_WITHOUT_EVENTS``."""
    z = stats.norm.ppf(0.5 + 0.5 * confidence)
    if p <= 0.0:
        u = BOUND_WITHOUT_EVENTS  # Wilson's upper bound at k = 0 is z^2 / (n + z^2)
        return math.ceil(z * z * (1.0 - u) / u)
    target = relative * p
    hi = 10.0
    while wilson_half_width(p, hi, confidence) > target:
        hi *= 10.0
    n = optimize.brentq(lambda n: wilson_half_width(p, n, confidence) - target, 1.0, hi)
    return math.ceil(n)


def breach_figures(breaches: int, placed: int) -> dict:
    """Breach rate, its Wilson interval and the placements a stated precision needs."""
    p = breaches / placed if placed else float("nan")
    low, high = wilson_interval(breaches, placed)
    return {
        "breaches": breaches,
        "placed": placed,
        "rate": p,
        "wilson_low": low,
        "wilson_high": high,
        "confidence": CONFIDENCE,
        "placements_needed": placements_needed(p) if placed else None,
        "precision": (
            f"+/-{100 * RELATIVE_PRECISION:.0f} % of the rate"
            if breaches
            else f"upper bound below {100 * BOUND_WITHOUT_EVENTS:.0f} % with no breach"
        ),
    }
