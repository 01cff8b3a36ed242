"""The intervals of every report: t-intervals of means and of paired differences, exact
(Clopper-Pearson) intervals of success rates and of paired success differences (McNemar).

Quantiles come from `scipy.special` (``stdtrit``, ``betaincinv``): the same functions
``scipy.stats.t.ppf`` and ``scipy.stats.beta.ppf`` call, bit for bit, without the second it
takes to import ``scipy.stats``.
"""

from __future__ import annotations

import numpy as np

CONFIDENCE = 0.95  # every interval of the reports (pipeline.report.text.CONFIDENCE_PCT)


def _t_half(v: np.ndarray) -> float:
    """Half the width of the two-sided CONFIDENCE t-interval of the mean of v (v.size >= 2)."""
    from scipy.special import stdtrit

    return float(stdtrit(v.size - 1, 0.5 + CONFIDENCE / 2) * v.std(ddof=1) / np.sqrt(v.size))


def t_interval(values) -> tuple[float | None, float | None, float | None]:
    """Mean and its two-sided CONFIDENCE t-interval over the values that are not None (None
    where undefined); a NaN or infinite value makes all three NaN (as `mean_sd`)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return None, None, None
    if not np.isfinite(v).all():
        return (float("nan"),) * 3
    m = float(v.mean())
    if v.size < 2:
        return m, None, None
    half = _t_half(v)
    return m, m - half, m + half


def paired_ci(a, b) -> tuple[float, float, float]:
    """Mean of the paired differences a - b and its t-interval: (mean, low, high); one pair has
    no interval (NaN)."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    m = float(d.mean())
    if d.size < 2:
        return m, float("nan"), float("nan")
    half = _t_half(d)
    return m, m - half, m + half


def clopper_pearson(k: int, n: int) -> tuple[float, float]:
    """The exact (Clopper-Pearson) CONFIDENCE interval of a binomial proportion k / n."""
    from scipy.special import betaincinv

    a = 1.0 - CONFIDENCE
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1 - a / 2))
    return lo, hi


def paired_success(base: np.ndarray, variant: np.ndarray) -> dict:
    """Paired 0/1 outcomes (the same trials): the difference of the success rates and its exact
    McNemar-type interval, conditional on the b + c discordant pairs (c = variant only succeeds,
    b = base only): c ~ Binomial(b + c, p), the Clopper-Pearson interval of p mapped to
    (b + c)(2p - 1) / n. In percentage points."""
    base, variant = np.asarray(base, dtype=bool), np.asarray(variant, dtype=bool)
    n = base.size
    b, c = int(np.sum(base & ~variant)), int(np.sum(~base & variant))
    if b + c == 0:
        lo = hi = 0.0
    else:
        p_lo, p_hi = clopper_pearson(c, b + c)
        lo, hi = (b + c) * (2 * p_lo - 1) / n, (b + c) * (2 * p_hi - 1) / n
    return {"d_success_pct": 100.0 * (c - b) / n if n else float("nan"), "d_success_lo": 100.0 * lo,
            "d_success_hi": 100.0 * hi, "discordant_base_only": b, "discordant_variant_only": c}


def paired_success_ci(a, b) -> tuple[float, float, float]:
    """`paired_success` of variant a over base b as (difference, low, high), in points."""
    r = paired_success(b, a)
    return r["d_success_pct"], r["d_success_lo"], r["d_success_hi"]
