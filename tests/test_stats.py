"""Exact Student-t quantiles, the paired per-seed difference, its MDE and the verdict rule
(dms_ray.reproduce.stats): known table values and known answers."""

from __future__ import annotations

import math

import pytest

from dms_ray.reproduce.stats import (
    betainc,
    difference,
    minimum_detectable_effect,
    paired_difference,
    summarize,
    t975,
    t_cdf,
    t_quantile,
    verdict,
)

# t_{q, df}: integer df from standard tables (full precision), real df (Welch) from the
# regularized incomplete beta function in 40-digit arithmetic (mpmath)
KNOWN = [(0.975, 1, 12.706204736174707), (0.975, 2, 4.302652729749464),
         (0.975, 4, 2.7764451051977987), (0.975, 30, 2.0422724563012373),
         (0.8, 4, 0.94096457723518136), (0.975, 2.5, 3.5746548420036818),
         (0.975, 3.7, 2.8675207071911885), (0.975, 7.31, 2.3444471139832938),
         (0.8, 2.5, 1.0101638747222389), (0.975, 0.7, 36.611415031588642)]


@pytest.mark.parametrize(("q", "df", "expected"), KNOWN)
def test_t_quantiles_match_tables(q, df, expected):
    assert t_quantile(q, df) == pytest.approx(expected, abs=1e-6, rel=1e-12)
    assert t_cdf(t_quantile(q, df), df) == pytest.approx(q, abs=1e-13)


def test_t_quantile_closed_forms_symmetry_and_limits():
    for q in (0.6, 0.9, 0.99, 0.999):
        assert t_quantile(q, 1) == pytest.approx(math.tan(math.pi * (q - 0.5)), rel=1e-12)
        assert t_quantile(q, 2) == pytest.approx((2 * q - 1) / math.sqrt(2 * q * (1 - q)),
                                                 rel=1e-12)
        assert t_quantile(1 - q, 3.3) == pytest.approx(-t_quantile(q, 3.3), rel=1e-12)
    assert t_quantile(0.975, math.inf) == pytest.approx(1.959963984540054, rel=1e-12)
    assert t_quantile(0.975, 1e6) == pytest.approx(1.959966356600101, rel=1e-9)
    # the old linear interpolation in df was too wide between table entries (2.5: +4.7 %)
    assert t975(2.5) < (4.303 + 3.182) / 2 - 0.16
    assert betainc(2.0, 3.0, 0.4) == pytest.approx(0.5248, abs=1e-12)  # 1 - sum_{k<2} C(4,k)...
    for bad in ((0.0, 3), (1.0, 3), (0.5, 0), (0.5, -1)):
        with pytest.raises(ValueError):
            t_quantile(*bad)


def test_paired_difference_known_answer_and_mde():
    base = {0: 2.0, 1: 2.4, 2: 1.6}
    row = {0: 1.9, 1: 2.28, 2: 1.52}  # differences -0.1, -0.12, -0.08: mean -0.1, sd 0.02
    d = paired_difference(base, row)
    half = 4.302652729749464 * 0.02 / math.sqrt(3)
    assert d.paired and d.n == 3
    assert (d.diff, d.lo, d.hi) == pytest.approx((-0.1, -0.1 - half, -0.1 + half), rel=1e-9)
    mde = (4.302652729749464 + 1.0606601717798212) * 0.02 / math.sqrt(3)  # t_{0.8, 2}
    assert d.mde == pytest.approx(mde, rel=1e-9) == minimum_detectable_effect(0.02, 3)
    assert verdict(d) == "holds"
    # the same numbers unpaired: the seeds' spread hides the shift (Welch)
    assert not difference(summarize(list(base.values())), summarize(list(row.values()))).separated
    # only the shared seeds are paired; one pair has no spread
    assert paired_difference({0: 1.0, 1: 2.0}, {1: 2.5, 7: 0.0}).n == 1
    assert verdict(paired_difference({0: 1.0}, {0: 0.5})) == "n < 2"
    assert verdict(paired_difference({}, {0: 0.5})) == "not measured"


def test_verdict_rule_holds_reversed_within_noise_with_mde():
    up = paired_difference({0: 1.0, 1: 2.0, 2: 3.0}, {0: 1.5, 1: 2.6, 2: 3.4})
    assert verdict(up) == "reversed"
    noisy = paired_difference({0: 2.0, 1: 2.0, 2: 2.0, 3: 2.0, 4: 2.0},
                              {0: 1.8, 1: 2.3, 2: 1.9, 3: 2.1, 4: 1.85})
    diffs = [-0.2, 0.3, -0.1, 0.1, -0.15]
    mean = sum(diffs) / 5
    sd = math.sqrt(sum((x - mean) ** 2 for x in diffs) / 4)
    mde = (t_quantile(0.975, 4) + t_quantile(0.8, 4)) * sd / math.sqrt(5)
    assert noisy.mde == pytest.approx(mde, rel=1e-12)
    assert verdict(noisy) == f"within noise (MDE {100 * mde / 2.0:.1f} %)"
