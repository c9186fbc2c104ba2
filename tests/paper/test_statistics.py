"""aocompanion.paper.statistics against independent computations: scipy's paired t-test and
one-sample t-test intervals, a Student-t quantile from a table, and best-linear choices with a
known answer and with a tie.

Tolerances: the module and scipy compute the same float64 formula (mean ± t · sd / √n) by
different routes (scipy goes through the standard error and its own summation), so they agree to
a few ulp; ``rel=1e-12`` leaves room for that and nothing else. The table quantile is given to 16
digits, hence ``rel=1e-12`` too.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from aocompanion.paper import claims, headline_points, statistics as S

T_975_DF4 = 2.7764451051977987  # t(0.975, 4), from a table
TOL = {"rel": 1e-12, "abs": 1e-15}

A = np.array([0.612, 0.655, 0.701, 0.598, 0.640])  # K Strehl of a controller, 5 simulations
B = np.array([0.580, 0.610, 0.690, 0.575, 0.601])  # of the reference, the same simulations


def test_paired_difference_is_scipys_paired_t_interval():
    st = S.paired_difference(A, B)
    ci = stats.ttest_rel(A, B).confidence_interval(S.CONFIDENCE)
    assert st.n == 5 and st.mean == pytest.approx(float(np.mean(A - B)), **TOL)
    assert st.lo == pytest.approx(ci.low, **TOL) and st.hi == pytest.approx(ci.high, **TOL)


def test_paired_gain_is_the_t_interval_of_the_per_simulation_ratios():
    g = A / B - 1
    st = S.paired_gain(A, B)
    ci = stats.ttest_1samp(g, 0.0).confidence_interval(S.CONFIDENCE)
    assert st.lo == pytest.approx(ci.low, **TOL) and st.hi == pytest.approx(ci.high, **TOL)
    # by hand, with the table's quantile
    half = T_975_DF4 * math.sqrt(((g - g.mean()) ** 2).sum() / 4) / math.sqrt(5)
    assert S.t_quantile(5) == pytest.approx(T_975_DF4, **TOL)
    assert S.t_half_width(g) == pytest.approx(half, **TOL)
    assert st.hi - st.mean == pytest.approx(half, **TOL)


def test_one_simulation_has_no_interval():
    assert math.isnan(S.t_half_width([0.3]))
    st = S.paired_gain([0.6], [0.5])
    assert st.n == 1 and math.isnan(st.lo) and math.isnan(st.hi) and st.positive
    assert st.text() == "+20.0 %" + S.NO_CI
    m, half = S.percent_gain_interval(np.array([0.6]), np.array([0.5]))
    assert m == pytest.approx(20.0) and math.isnan(half)
    assert S.pm_text(m, half, 2) == "+20.00 ± nan"


def test_percent_interval_is_the_paired_gain_in_percent_in_the_data_dtype():
    m, half = S.percent_gain_interval(A, B)
    st = S.paired_gain(A, B)
    assert m == pytest.approx(100 * st.mean, **TOL) and half == pytest.approx(100 * (st.hi - st.mean), **TOL)
    # float32 Strehls (the results files') stay float32: the same bits as computing it there
    a32, b32 = A.astype(np.float32), B.astype(np.float32)
    g32 = 100 * (a32 / b32 - 1)
    assert g32.dtype == np.float32
    m32, half32 = S.percent_gain_interval(a32, b32)
    assert m32 == float(g32.mean())
    assert half32 == pytest.approx(T_975_DF4 * float(g32.std(ddof=1)) / math.sqrt(5), **TOL)
    assert S.pm_text(1.25, 0.349) == "+1.2 ± 0.3" and S.pm_text(-0.5, 0.25, 2) == "-0.50 ± 0.25"


def test_unpaired_samples_are_refused():
    with pytest.raises(ValueError, match="unpaired"):
        S.paired_gain(A, B[:3])
    with pytest.raises(ValueError, match="unpaired"):
        S.paired_difference(A, B[:3])
    with pytest.raises(ValueError, match="no samples"):
        S.Stat.of([])


def test_best_linear_known_answer_tie_and_none():
    means = {"linear": 0.50, "adaptive": 0.62, "linear_noise_aware": 0.58}
    assert S.best_linear(list(means), means) == "adaptive"
    assert S.best_linear(list(means), means.get) == "adaptive"  # a callable works the same
    tie = {"linear": 0.6, "adaptive": 0.6, "linear_spatiotemporal": 0.55}
    assert S.best_linear(["linear", "adaptive", "linear_spatiotemporal"], tie) == "linear"  # first on a tie
    assert S.best_linear(["adaptive", "linear"], tie) == "adaptive"
    assert S.best_linear([], means) is None


def test_the_callers_use_this_module():
    # the names other code imports from claims are this module's objects
    assert claims.paired_gain is S.paired_gain and claims.Stat is S.Stat
    assert claims.CONFIDENCE == S.CONFIDENCE == 0.95 and claims.NO_CI is S.NO_CI
    assert headline_points.gain_over is S.gain_over and headline_points.best_linear is S.best_linear
    assert claims.gain_over is S.gain_over


def test_holm_corrects_a_family_and_a_family_of_one_is_the_interval_rule():
    from aocompanion.paper.statistics import holm_positive

    Stat = S.Stat
    marginal = Stat.of([0.01, 0.02, 0.03, 0.04])   # t = 3.87 on 3 dof: one-sided p = 0.015
    strong = Stat.of([0.50, 0.51, 0.52, 0.53])     # p ~ 1e-6
    null = Stat.of([-0.02, 0.01, 0.0, -0.01])
    assert marginal.positive and 0.01 < marginal.p_positive < 0.02
    assert holm_positive({"m": marginal}) == {"m": True}  # alone: the CI rule
    # four conditions: the marginal one fails alpha/3 = 0.0083 once the strong one is rejected
    out = holm_positive({"a": marginal, "b": strong, "c": null, "d": null})
    assert out == {"a": False, "b": True, "c": False, "d": False}
    single = Stat.of([0.3])  # n = 1: no p-value, the sign rule
    assert holm_positive({"x": single, "a": marginal}) == {"x": True, "a": True}


def test_ratio_gain_is_the_gain_of_the_means_and_ignores_a_lost_reference_simulation():
    """A reference that lost lock in one of 25 simulations (K Strehl 0.1 %): the mean of the
    per-simulation ratios is ruled by that one (+3 086 % here), the ratio of the means is not,
    and gain_over picks it; with every reference simulation in lock gain_over is paired_gain."""
    ref = np.r_[np.full(24, 0.70), 0.001]
    net = np.full(25, 0.77)
    assert S.paired_gain(net, ref).mean > 20  # > +2 000 %: the artefact
    g = S.ratio_gain(net, ref)
    assert g.kind == "ratio of means" and g.n == 25
    assert g.mean == pytest.approx(net.mean() / ref.mean() - 1, rel=1e-12)  # +14.6 %
    assert S.gain_over(net, ref) == g
    held = np.full(25, 0.70) + np.linspace(-0.01, 0.01, 25)
    assert S.gain_over(net, held) == S.paired_gain(net, held)
    assert S.gain_over(net, held).kind == "paired"
    assert math.isnan(S.ratio_gain([0.5], [0.4]).lo)
    with pytest.raises(ValueError, match="no ratio"):
        S.ratio_gain([0.5, 0.5], [0.0, 0.0])


def test_ratio_gain_interval_covers_the_ratio_of_population_means_95_percent_of_the_time():
    """Coverage of the delta-method interval against the known ratio of the population means,
    on 4 000 draws of 25 paired simulations shaped like the faint end (references spread over
    5-80 % K Strehl, the network ×1.2 with 3-point scatter). Tolerance: the binomial standard
    error of a coverage over 4 000 draws is 0.0034; [0.93, 0.965] is the nominal 0.95 within
    -6 / +4 of them, wider below for the linearisation's small-sample shortfall (measured 0.959
    with this seed)."""
    rng = np.random.default_rng(7)
    ref = rng.uniform(0.05, 0.80, size=(4000, 25))
    net = 1.2 * ref + rng.normal(0, 0.03, size=ref.shape)
    true = 0.2  # E[net] / E[ref] − 1
    hits = sum(g.lo <= true <= g.hi for g in (S.ratio_gain(a, b) for a, b in zip(net, ref)))
    assert 0.93 <= hits / 4000 <= 0.965, hits / 4000
