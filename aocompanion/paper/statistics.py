"""The statistics every claim, table and summary row rests on, written once.

All comparisons are *paired*: the controllers ran on the same simulations (same seeds, so the
same atmosphere and, where they make the same measurement, the same noise draws), so every
quantity is formed per simulation first and only then averaged.

* paired relative gain of a controller over a reference: per simulation ``g_i = S_i / R_i − 1``
  (``S``, ``R``: K-band Strehl ratios, fractions in [0, 1], one value per simulation);
* paired difference: per simulation ``d_i = a_i − b_i`` (any unit: Strehl, gain, nm²);
* over a reference that lost lock in some simulation (``R_i`` < :data:`LOCK_STREHL`), where
  ``S_i / R_i`` is a ratio to almost nothing and one such simulation swamps the mean: the gain of
  the means ``S̄ / R̄ − 1``, its interval from the linearised ratio estimator (:func:`ratio_gain`);
* over the ``n`` simulations: the mean ``x̄`` and the Student-t confidence interval at
  :data:`CONFIDENCE`, ``x̄ ± t(0.5 + CONFIDENCE / 2, n − 1) · sd / √n`` with ``sd`` the sample
  standard deviation (``ddof=1``); with one simulation there is no interval (NaN);
* the best linear predictor at a point: the linear predictor of highest mean K Strehl there, the
  first in the registry's order on a tie.

Nothing here knows about controllers, files or presets: the callers (``claims``,
``headline_points``, ``reproduce``) select the samples and pass plain arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95  # the two-sided confidence level of every interval
NO_CI = " (n=1, no CI)"  # what Stat.text says instead of an interval when n = 1
# below this K Strehl (a simulation's, or the claims' mean) a loop has lost lock: a ratio over it is
# not read as a gain
LOCK_STREHL = 0.1


def t_quantile(n: int, confidence: float = CONFIDENCE) -> float:
    """The Student-t quantile ``t(0.5 + confidence / 2, n − 1)`` of a two-sided interval over
    ``n`` ≥ 2 samples (``confidence`` = 0.95: ``t(0.975, n − 1)``, 4.303 for n = 3)."""
    return float(stats.t.ppf(0.5 + confidence / 2, n - 1))


def t_half_width(samples) -> float:
    """Half-width of the Student-t interval of the mean of ``samples`` at :data:`CONFIDENCE`:
    ``t(0.5 + CONFIDENCE / 2, n − 1) · sd / √n``, ``sd`` with ``ddof=1``, ``n`` the number of
    samples (flattened); NaN when n < 2 (one simulation: no interval).

    samples : array-like, one value per simulation, in any unit (the half-width is in the same
        unit); the standard deviation is taken in the array's own dtype (float32 results files
        stay float32, as the summary has always computed them).
    """
    x = np.asarray(samples).ravel()
    if x.size < 2:
        return math.nan
    return t_quantile(x.size) * float(x.std(ddof=1)) / math.sqrt(x.size)


@dataclass(frozen=True)
class Stat:
    """Mean and Student-t CI at :data:`CONFIDENCE` of per-simulation samples (``lo``/``hi``
    NaN when n = 1).

    mean, lo, hi : in the samples' unit (gains: fractions, 0.05 = +5 %); n : number of samples.
    """

    mean: float
    lo: float
    hi: float
    n: int
    # "paired": the mean of per-simulation samples; "ratio of means": ratio_gain's estimator
    kind: str = "paired"

    @classmethod
    def of(cls, samples) -> "Stat":
        """From ``samples`` (array-like of any shape, flattened; one value per simulation),
        taken as float64: ``mean ± t_half_width``. Empty or non-finite samples are refused."""
        x = np.asarray(samples, dtype=float).ravel()
        if x.size == 0:
            raise ValueError("no samples")
        if not np.isfinite(x).all():
            raise ValueError(f"non-finite samples {x}")
        m = float(x.mean())
        if x.size == 1:
            return cls(m, math.nan, math.nan, 1)
        half = t_half_width(x)
        return cls(m, m - half, m + half, int(x.size))

    @property
    def has_ci(self) -> bool:
        return self.n > 1

    @property
    def positive(self) -> bool:
        """Significantly > 0: the CI's lower bound is > 0 (n = 1: the sign of the estimate)."""
        return self.lo > 0 if self.has_ci else self.mean > 0

    @property
    def negative(self) -> bool:
        """Significantly < 0: the CI's upper bound is < 0 (n = 1: the sign of the estimate)."""
        return self.hi < 0 if self.has_ci else self.mean < 0

    @property
    def p_positive(self) -> float:
        """One-sided p-value of "mean > 0" (Student t, n − 1 degrees of freedom, the standard
        error the interval was built from); NaN when n = 1. ``positive`` is ``p_positive <
        (1 − CONFIDENCE) / 2``."""
        if not self.has_ci:
            return math.nan
        se = (self.hi - self.lo) / (2 * t_quantile(self.n))
        if se == 0:
            return 0.0 if self.mean > 0 else 1.0
        return float(stats.t.sf(self.mean / se, self.n - 1))

    def text(self, scale: float = 100.0, unit: str = " %", digits: int = 1) -> str:
        """``+3.1 % [+1.2, +5.0]`` (gains as fractions, shown in % by default); with n = 1 the
        estimate followed by :data:`NO_CI`."""
        f = f"{{:+.{digits}f}}"
        s = f.format(scale * self.mean) + unit
        if not self.has_ci:
            return s + NO_CI
        return s + f" [{f.format(scale * self.lo)}, {f.format(scale * self.hi)}]"

    def as_dict(self) -> dict:
        return {"mean": self.mean, "ci_low": self.lo, "ci_high": self.hi, "n": self.n, "kind": self.kind}


def holm_positive(family: Mapping, alpha: float = (1 - CONFIDENCE) / 2) -> dict:
    """Which of ``family``'s :class:`Stat` s are significantly > 0 after the Holm–Bonferroni
    correction over the family (one-sided, familywise level ``alpha``; the default matches the
    intervals' own one-sided level, so a family of one is ``Stat.positive``).

    Holm's step-down: sort the p-values ascending, reject while ``p_(k) ≤ alpha / (m − k)``
    (k = 0, 1, ...), stop at the first that fails. Stats with n = 1 have no p-value and keep
    their sign rule (the claims say so: signs only). Returns {key: bool} in ``family``'s order.
    """
    out = {k: bool(s.positive) for k, s in family.items() if not s.has_ci}
    tested = sorted(((s.p_positive, k) for k, s in family.items() if s.has_ci), key=lambda pk: pk[0])
    m = len(tested)
    rejecting = True
    for i, (p, k) in enumerate(tested):
        rejecting = rejecting and p <= alpha / (m - i)
        out[k] = rejecting
    return {k: out[k] for k in family}


def _paired(a, b, what: str = "samples") -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"unpaired {what}: shapes {a.shape} and {b.shape}")
    return a, b


def relative_gain(s, s_ref) -> np.ndarray:
    """Per-simulation relative gain ``s / s_ref − 1`` (a fraction: 0.05 = +5 %).

    s, s_ref : K Strehl (fractions) of the controller and of the reference on the same
        simulations, arrays of the same shape (typically ``[sim]``); computed in their dtype.
    """
    a, b = _paired(s, s_ref, "Strehls")
    return a / b - 1.0


def paired_gain(s_net, s_ref) -> Stat:
    """Paired relative gain of a controller over a reference: per simulation
    ``s_net / s_ref − 1`` (fractions, float64), its mean and CI over simulations (:class:`Stat`).

    s_net, s_ref : K Strehl (fractions) per simulation, arrays of the same shape.
    """
    return Stat.of(relative_gain(np.asarray(s_net, dtype=float), np.asarray(s_ref, dtype=float)))


def ratio_gain(s_net, s_ref) -> Stat:
    """Relative gain of the mean K Strehls, ``S̄ / R̄ − 1`` (a fraction), with the Student-t
    interval of the linearised ratio estimator (the delta method, paired): per simulation
    ``d_i = S_i − ρ·R_i`` with ``ρ = S̄ / R̄``, ``se(ρ) = sd(d) / (√n · R̄)``, and
    ``ρ − 1 ± t(0.5 + CONFIDENCE / 2, n − 1) · se(ρ)`` (NaN with one simulation). ``kind`` is
    "ratio of means".

    The gain to quote over a reference that lost lock in some simulations (K Strehl ≪ 1 there):
    the mean of ``S_i / R_i`` is then ruled by the ratios to almost nothing, and its interval
    spans thousands of per cent; the ratio of the means weighs each simulation by its Strehl.

    s_net, s_ref : K Strehl (fractions) per simulation, arrays of the same shape, taken as
        float64; the reference's mean must be > 0.
    """
    a, b = _paired(np.asarray(s_net, dtype=float).ravel(), np.asarray(s_ref, dtype=float).ravel(), "Strehls")
    if a.size == 0:
        raise ValueError("no samples")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError(f"non-finite Strehls {a}, {b}")
    ref = float(b.mean())
    if ref <= 0:
        raise ValueError(f"the reference's mean K Strehl is {ref}: no ratio")
    rho = float(a.mean()) / ref
    if a.size == 1:
        return Stat(rho - 1, math.nan, math.nan, 1, kind="ratio of means")
    half = t_half_width(a - rho * b) / ref
    return Stat(rho - 1, rho - 1 - half, rho - 1 + half, int(a.size), kind="ratio of means")


def gain_over(s_net, s_ref) -> Stat:
    """The gain of a controller over a reference as the tables quote it: :func:`paired_gain`
    while the reference holds lock in every simulation (K Strehl ≥ :data:`LOCK_STREHL`),
    :func:`ratio_gain` once it lost lock in any (``Stat.kind`` says which).

    s_net, s_ref : K Strehl (fractions) per simulation, arrays of the same shape.
    """
    if (np.asarray(s_ref) < LOCK_STREHL).any():
        return ratio_gain(s_net, s_ref)
    return paired_gain(s_net, s_ref)


def paired_difference(a, b) -> Stat:
    """Mean of paired differences: per simulation ``a − b``, its mean and CI (:class:`Stat`).

    a, b : one value per simulation each (same shape, same unit: Strehl fractions, gains,
        nm²); e.g. the change of a gain between two operating points on the same seeds.
    """
    a, b = _paired(a, b)
    return Stat.of(a - b)


def percent_gain_interval(s, s_ref) -> tuple[float, float]:
    """Paired relative gain in percent, ``g_i = 100 · (s_i / s_ref_i − 1)``, as ``(mean of g,
    t_half_width(g))`` (the half-width NaN for one simulation).

    s, s_ref : K Strehl (fractions) per simulation, arrays of the same shape, computed in their
        own dtype (float32 from the results files), the summary's arithmetic since it was
        written; :func:`paired_gain` gives the same gain as a float64 :class:`Stat` of fractions.
    """
    g = 100 * relative_gain(s, s_ref)
    return float(g.mean()), t_half_width(g)


def pm_text(mean: float, half: float, digits: int = 1) -> str:
    """``+3.1 ± 0.4`` (``digits`` decimals; ``nan`` for a missing half-width)."""
    return f"{mean:+.{digits}f} ± {half:.{digits}f}"


def highest(names: Sequence[str], mean: Callable[[str], float] | Mapping[str, float]) -> str | None:
    """The name of ``names`` with the largest ``mean(name)``; the first of ``names`` on a tie;
    None when ``names`` is empty.

    names : candidates, in the order that decides ties; mean : name → its mean (a callable or a
        mapping), e.g. a mean K Strehl (fraction) or a mean gain.
    """
    key = mean.__getitem__ if isinstance(mean, Mapping) else mean
    return max(names, key=key) if names else None


def best_linear(linear: Sequence[str], mean_strehl: Callable[[str], float] | Mapping[str, float]) -> str | None:
    """The best linear predictor at a point: of ``linear`` (the linear predictors present, in
    the controller registry's order), the one with the highest mean K Strehl over the point's
    simulations, the first in that order on a tie; None when there is none.

    mean_strehl : name → mean K Strehl (fraction) at the point, a callable or a mapping.
    """
    return highest(linear, mean_strehl)
