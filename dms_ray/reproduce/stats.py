"""Seed statistics for the page: mean ± std over runs, exact Student-t quantiles, the paired
per-seed difference of two rows with its minimum detectable effect, and the verdict rule.

**Paired design.** Within a backbone every row of a seed starts from that seed's initial
weights and sees that seed's batch order (:func:`dms_ray.reproduce.ablation.depth_overrides`
sets ``train.seed``; :mod:`dms_ray.depth.loop` seeds the init and the batches from it alone).
So two rows are compared seed by seed: ``d_i = row_i - base_i`` over the seeds both finished,
with the paired t interval ``mean(d) ± t_{0.975, n-1} · sd(d) / sqrt(n)``
(:func:`paired_difference`). Rows that do not share seeds fall back to Welch's interval
(:func:`difference`).

**Verdict** (:func:`verdict`, lower is better): ``holds`` when the interval lies below 0,
``reversed`` when it lies above 0, else ``within noise (MDE x)`` with the minimum detectable
effect ``x`` of the comparison (:func:`minimum_detectable_effect`): how large a change could
hide in that noise.

No scipy: the t distribution function is the regularized incomplete beta function
(:func:`betainc`, Lentz's continued fraction), inverted by safeguarded Newton steps
(:func:`t_quantile`); exact to ~1e-12 for any real ``df > 0``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

ALPHA = 0.05  # two-sided
POWER = 0.8

# --------------------------------------------------------------------------------------------
# Student's t, exactly
# --------------------------------------------------------------------------------------------

_FPMIN = 1e-300


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _FPMIN else _FPMIN)
    h = d
    for m in range(1, 100_000):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                   -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > _FPMIN else _FPMIN)
            c = 1.0 + aa / c
            c = c if abs(c) > _FPMIN else _FPMIN
            h *= d * c
        if abs(d * c - 1.0) < 1e-16:
            return h
    raise ArithmeticError(f"incomplete beta: no convergence for a={a}, b={b}, x={x}")


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function ``I_x(a, b)``, ``a, b > 0``, ``0 <= x <= 1``."""
    if not (a > 0 and b > 0 and 0.0 <= x <= 1.0):
        raise ValueError(f"betainc needs a, b > 0 and 0 <= x <= 1, got {a}, {b}, {x}")
    if x in (0.0, 1.0):
        return x
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_sf(t: float, df: float) -> float:
    """Upper tail ``P(T > t)`` of Student's t with ``df > 0`` degrees of freedom (real df:
    Welch's). ``df = inf`` is the normal."""
    if not df > 0:
        raise ValueError(f"degrees of freedom must be > 0, got {df}")
    if math.isinf(df):
        return 0.5 * math.erfc(t / math.sqrt(2.0))
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))  # P(|T| > |t|) / 2
    return tail if t >= 0 else 1.0 - tail


def t_cdf(t: float, df: float) -> float:
    return 1.0 - t_sf(t, df)


def _t_pdf(t: float, df: float) -> float:
    if math.isinf(df):
        return math.exp(-t * t / 2.0) / math.sqrt(2.0 * math.pi)
    return math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)
                    - 0.5 * math.log(df * math.pi) - (df + 1) / 2 * math.log1p(t * t / df))


def t_quantile(q: float, df: float) -> float:
    """The ``q`` quantile of Student's t with ``df > 0`` (real) degrees of freedom, exact:
    the root of ``P(T > t) = 1 - q`` by Newton steps kept inside a bisection bracket."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile level must be in (0, 1), got {q}")
    if not df > 0:
        raise ValueError(f"degrees of freedom must be > 0, got {df}")
    if q < 0.5:
        return -t_quantile(1.0 - q, df)
    if q == 0.5:
        return 0.0
    p = 1.0 - q  # upper tail to reach
    lo, hi = 0.0, 1.0
    while t_sf(hi, df) > p:  # bracket: sf(lo) > p >= sf(hi)
        lo, hi = hi, hi * 2.0
    t = 0.5 * (lo + hi)
    for _ in range(200):
        f = t_sf(t, df) - p  # decreasing in t
        if f > 0:
            lo = t
        else:
            hi = t
        dens = _t_pdf(t, df)
        step = f / dens if dens > 0 else math.inf
        nxt = t + step
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - t) <= 1e-15 * max(1.0, abs(t)) or hi - lo <= 1e-15 * max(1.0, hi):
            return nxt
        t = nxt
    return t


def t975(df: float) -> float:
    """The 97.5 % quantile of t with ``df`` degrees of freedom (exact; real df allowed)."""
    return t_quantile(0.975, df)


# --------------------------------------------------------------------------------------------
# summaries, Welch, paired
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Summary:
    """Mean, sample standard deviation (ddof 1; NaN for n < 2) and n of the finite values."""

    mean: float
    std: float
    n: int

    def text(self, digits: int = 3) -> str:
        if self.n == 0:
            return "–"
        if self.n < 2:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


def _finite(v: object) -> bool:
    return v is not None and math.isfinite(float(v))  # type: ignore[arg-type]


def summarize(values: Sequence[float]) -> Summary:
    xs = [float(v) for v in values if _finite(v)]
    if not xs:
        return Summary(math.nan, math.nan, 0)
    mean = sum(xs) / len(xs)
    if len(xs) < 2:
        return Summary(mean, math.nan, 1)
    var = sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)
    return Summary(mean, math.sqrt(var), len(xs))


@dataclass(frozen=True)
class Difference:
    """``b - a`` with its 95 % interval (``lo``, ``hi``; NaN bounds when either side has
    fewer than two runs, or fewer than two shared seeds for a paired one), ``relative`` =
    ``(b - a) / a``, the minimum detectable effect ``mde`` (same unit; NaN where undefined),
    ``n`` (pairs, or the smaller side for Welch) and whether the interval is ``paired``."""

    diff: float
    lo: float
    hi: float
    relative: float  # (b - a) / a
    mde: float = math.nan
    n: int = 0
    paired: bool = False
    base_mean: float = math.nan

    @property
    def separated(self) -> bool:
        """The interval excludes 0 (the difference exceeds the runs' spread)."""
        return math.isfinite(self.lo) and (self.lo > 0 or self.hi < 0)

    @property
    def mde_relative(self) -> float:
        """The MDE as a fraction of the base row's mean."""
        if not (math.isfinite(self.mde) and math.isfinite(self.base_mean)) or self.base_mean == 0:
            return math.nan
        return self.mde / abs(self.base_mean)


def difference(a: Summary, b: Summary) -> Difference:
    """Welch's interval for ``mean(b) - mean(a)`` (unpaired rows): se = sqrt(s_a²/n_a +
    s_b²/n_b), df from the Welch–Satterthwaite equation, exact t quantiles; MDE
    ``(t_{0.975, df} + t_{0.8, df}) · se``. Two rows with zero spread and different means are
    separated."""
    diff = b.mean - a.mean
    rel = diff / a.mean if a.n and a.mean != 0 else math.nan
    n = min(a.n, b.n)
    if a.n < 2 or b.n < 2:
        return Difference(diff, math.nan, math.nan, rel, n=n, base_mean=a.mean)
    va, vb = a.std ** 2 / a.n, b.std ** 2 / b.n
    se = math.sqrt(va + vb)
    if se == 0:
        return Difference(diff, diff, diff, rel, 0.0, n, base_mean=a.mean)
    df = (va + vb) ** 2 / (va ** 2 / (a.n - 1) + vb ** 2 / (b.n - 1))
    half = t975(df) * se
    mde = (t975(df) + t_quantile(POWER, df)) * se
    return Difference(diff, diff - half, diff + half, rel, mde, n, base_mean=a.mean)


def minimum_detectable_effect(sd_diff: float, n: int, alpha: float = ALPHA,
                              power: float = POWER) -> float:
    """The smallest true mean difference a paired t test of ``n`` pairs detects with
    ``power`` at two-sided level ``alpha``, given the per-pair differences' standard deviation:

        MDE = (t_{1 - alpha/2, n-1} + t_{power, n-1}) · sd_diff / sqrt(n)

    (the usual noncentral-t approximation with central t quantiles, as in power tables for
    the paired / one-sample t test). NaN for n < 2."""
    if n < 2 or not math.isfinite(sd_diff):
        return math.nan
    df = n - 1
    return (t_quantile(1 - alpha / 2, df) + t_quantile(power, df)) * sd_diff / math.sqrt(n)


def paired_difference(base: Mapping[int, float], row: Mapping[int, float]) -> Difference:
    """``row - base`` seed by seed (keys: seeds; the seeds both have finite values): mean of
    the per-seed differences, the paired t 95 % interval ``mean ± t_{0.975, n-1} ·
    sd_d / sqrt(n)`` and :func:`minimum_detectable_effect`. ``relative`` is the mean
    difference over the base's mean on the same seeds."""
    seeds = sorted(s for s in base if s in row and _finite(base[s]) and _finite(row[s]))
    if not seeds:
        return Difference(math.nan, math.nan, math.nan, math.nan, paired=True)
    d = [float(row[s]) - float(base[s]) for s in seeds]
    n = len(d)
    base_mean = sum(float(base[s]) for s in seeds) / n
    mean = sum(d) / n
    rel = mean / base_mean if base_mean != 0 else math.nan
    if n < 2:
        return Difference(mean, math.nan, math.nan, rel, n=n, paired=True, base_mean=base_mean)
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    half = t975(n - 1) * sd / math.sqrt(n)
    return Difference(mean, mean - half, mean + half, rel, minimum_detectable_effect(sd, n), n,
                      True, base_mean)


# --------------------------------------------------------------------------------------------
# the verdict rule
# --------------------------------------------------------------------------------------------

HOLDS, REVERSED, NOISE = "holds", "reversed", "within noise"


def verdict_kind(d: Difference) -> str:
    """``holds`` (lower beyond the noise), ``reversed`` (higher beyond it), ``within noise``,
    ``n < 2`` (no spread to judge against) or ``not measured``."""
    if not math.isfinite(d.diff):
        return "not measured"
    if not math.isfinite(d.lo):
        return "n < 2"
    if not d.separated:
        return NOISE
    return HOLDS if d.diff < 0 else REVERSED


def mde_text(d: Difference) -> str:
    """``MDE 12.3 %`` of the base's mean (or in the metric's unit when the base is 0)."""
    if math.isfinite(d.mde_relative):
        return f"MDE {100 * d.mde_relative:.1f} %"
    return f"MDE {d.mde:.3g}" if math.isfinite(d.mde) else "MDE –"


def verdict(d: Difference) -> str:
    """The page's verdict on a lower-is-better change: ``holds`` / ``reversed`` /
    ``within noise (MDE x)`` / ``n < 2`` / ``not measured``."""
    kind = verdict_kind(d)
    return f"{NOISE} ({mde_text(d)})" if kind == NOISE else kind


def lower_verdict(base: Summary, row: Summary) -> str:
    """Welch's verdict on unpaired rows: ``lower`` / ``higher`` (the interval excludes 0),
    ``within noise``, or ``n < 2`` (no spread to compare against)."""
    kind = verdict_kind(difference(base, row))
    return {HOLDS: "lower", REVERSED: "higher"}.get(kind, kind)
