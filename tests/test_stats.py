"""pipeline.report.stats: the intervals of every report, against scipy.stats."""

import numpy as np
import pytest
from scipy import stats

from pipeline.report import stats as S


def test_the_quantiles_are_scipy_stats_bit_for_bit():
    """stdtrit and betaincinv are what t.ppf and beta.ppf compute: the reports' numbers do not
    move with the lighter import."""
    tail = (1 - S.CONFIDENCE) / 2
    for n in range(2, 60):
        v = np.linspace(-1.0, 2.0, n) ** 2
        m, lo, hi = S.t_interval(v.tolist())
        half = float(stats.t.ppf(0.5 + S.CONFIDENCE / 2, n - 1) * v.std(ddof=1) / np.sqrt(n))
        assert (lo, hi) == (m - half, m + half)
        for k in range(n + 1):
            lo, hi = S.clopper_pearson(k, n)
            assert lo == (0.0 if k == 0 else float(stats.beta.ppf(tail, k, n - k + 1)))
            assert hi == (1.0 if k == n else float(stats.beta.ppf(1 - tail, k + 1, n - k)))


def test_paired_success_interval_and_clopper_pearson():
    # 20 pairs, 6 gained and 1 lost: c ~ Bin(7, p), CP(6, 7) = [0.4212, 0.9964]
    base = np.array([1] * 1 + [0] * 6 + [1] * 5 + [0] * 8, dtype=bool)
    var = np.array([0] * 1 + [1] * 6 + [1] * 5 + [0] * 8, dtype=bool)
    r = S.paired_success(base, var)
    assert (r["discordant_base_only"], r["discordant_variant_only"]) == (1, 6)
    assert r["d_success_pct"] == pytest.approx(25.0)
    lo, hi = S.clopper_pearson(6, 7)
    assert (lo, hi) == pytest.approx((0.42128, 0.99639), abs=1e-4)
    assert r["d_success_lo"] == pytest.approx(100 * 7 * (2 * lo - 1) / 20)
    assert r["d_success_hi"] == pytest.approx(100 * 7 * (2 * hi - 1) / 20)
    assert S.clopper_pearson(0, 20)[0] == 0.0 and S.clopper_pearson(20, 20)[1] == 1.0
    m, lo, hi = S.t_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(2.4842, abs=1e-3)  # t(0.975, 2) = 4.303, s = 1


def test_paired_ci_is_the_t_interval():
    a, b = np.array([1.0, 2.0, 4.0, 3.0]), np.array([0.5, 1.0, 2.0, 3.5])
    m, lo, hi = S.paired_ci(a, b)
    d = a - b
    half = stats.t.ppf(0.975, 3) * d.std(ddof=1) / 2.0
    assert m == pytest.approx(d.mean()) and lo == pytest.approx(m - half) and hi == pytest.approx(m + half)


def test_paired_success_interval_is_exact_on_the_discordant_pairs():
    same = np.array([True, False, True, True])
    assert S.paired_success_ci(same, same) == (0.0, 0.0, 0.0)  # no discordant pair: no evidence of a change
    a = np.array([True] * 8 + [False] * 12)
    b = np.array([False] * 6 + [True] * 2 + [False] * 12)  # 6 pairs a-only, 0 b-only, 14 concordant
    m, lo, hi = S.paired_success_ci(a, b)
    ci = stats.binomtest(6, 6).proportion_ci(method="exact")
    assert m == pytest.approx(30.0)  # (6 - 0) / 20 points
    assert (lo, hi) == pytest.approx((100 * (2 * ci.low - 1) * 6 / 20, 100 * (2 * ci.high - 1) * 6 / 20))
    assert lo > 0  # 6 wins, no loss: exact two-sided p = 2 / 2**6 < 0.05
    five = S.paired_success_ci(a[1:], b[1:])  # 5 wins, no loss: p = 2 / 2**5 > 0.05, the interval holds 0
    assert five[1] < 0 < five[2]
    assert S.paired_success_ci(b, a) == pytest.approx((-m, -hi, -lo))
