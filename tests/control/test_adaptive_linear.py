"""The adaptive (RLS) linear predictor: it converges to the batch least-squares fit
on stationary data (its batch invariance: tests/control/test_batch_invariance.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.adaptive_linear import AdaptiveLinearController
from aocompanion.control.linear import LinearPredictor, modal_basis, system_phase_metric
from aocompanion.sim.config import preset
from aocompanion.sim.params import SimParams


def _ar2(n_frames: int, n_modes: int, seed: int, freqs=(0.2, 0.9)) -> torch.Tensor:
    """[1, n_frames, n_modes] stationary AR(2) modal sequences (resonances at ``freqs`` rad per
    frame, spread over the modes) plus white measurement noise."""
    g = np.random.default_rng(seed)
    a1, a2 = 1.6 * np.cos(np.linspace(*freqs, n_modes)), -0.64
    x = np.zeros((n_frames + 200, n_modes))
    e = g.standard_normal(x.shape)
    for t in range(2, len(x)):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
    return torch.from_numpy(x[200:] + 0.3 * g.standard_normal((n_frames, n_modes)))[None]


def test_rls_without_forgetting_reaches_the_batch_least_squares_fit():
    """lambda = 1 and a prior worth 1e-6 frames: after N frames the RLS filter is the
    least-squares fit of those N (history, target) pairs; float64, so agreement to 1e-6
    relative (the prior's pull is ~1e-9, the rest is rounding over 3000 updates)."""
    H, lead, K, N = 6, 2, 3, 3000
    basis = torch.eye(K, dtype=torch.float64)
    ctrl = AdaptiveLinearController(LinearPredictor(basis, torch.zeros(K, H), history=H, lead=lead),
                                    forgetting=1.0, prior_frames=1e-6)
    a = _ar2(N + H + lead, K, seed=1)
    ctrl.w = torch.zeros(1, K, H, dtype=torch.float64)
    ctrl.start(a[:, :H + lead])
    xs, ys = [], []
    for t in range(H + lead - 1, a.shape[1]):
        x = a[:, t - lead - H + 1:t - lead + 1].transpose(1, 2)  # [1, K, H], oldest first
        ctrl.update(x, a[:, t])
        xs.append(x[0]), ys.append(a[0, t])
    X, Y = torch.stack(xs), torch.stack(ys)  # [N, K, H], [N, K]
    for k in range(K):
        w_ls = torch.linalg.lstsq(X[:, k], Y[:, k]).solution
        torch.testing.assert_close(ctrl.w[0, k], w_ls, rtol=1e-6, atol=1e-9)


def test_forgetting_follows_a_change_of_statistics():
    """With lambda = 0.99 (memory 100 frames) the filter fitted on one AR process moves to
    the other's least-squares fit within a few memories; with lambda = 1 it stays between."""
    H, lead, K = 4, 2, 1
    basis = torch.eye(K, dtype=torch.float64)
    seq = torch.cat([_ar2(2000, K, seed=2, freqs=(0.2, 0.2)), _ar2(2000, K, seed=3, freqs=(1.3, 1.3))], dim=1)
    fits = {}
    for lam in (0.99, 1.0):
        ctrl = AdaptiveLinearController(LinearPredictor(basis, torch.zeros(K, H), history=H, lead=lead),
                                        forgetting=lam, prior_frames=1.0)
        ctrl.w = torch.zeros(1, K, H, dtype=torch.float64)
        ctrl.start(seq[:, :H + lead])
        for t in range(H + lead - 1, seq.shape[1]):
            ctrl.update(seq[:, t - lead - H + 1:t - lead + 1].transpose(1, 2), seq[:, t])
        fits[lam] = ctrl.w[0, 0]
    tail = seq[0, -1500:, 0]
    X = torch.stack([tail[i:i + H] for i in range(len(tail) - H - lead + 1)])
    w_tail = torch.linalg.lstsq(X, tail[H + lead - 1:]).solution
    assert (fits[0.99] - w_tail).norm() < 0.25 * (fits[1.0] - w_tail).norm()


@pytest.fixture(scope="module")
def persistence(gemini):
    """A 'modal' predictor on the system's basis whose taps repeat the newest frame."""
    basis = modal_basis(gemini.context.command_matrix, system_phase_metric(gemini))
    w = torch.zeros(basis.shape[1], 20)
    w[:, -1] = 1.0
    return LinearPredictor(basis, w, history=20, lead=2)


def test_adaptive_controller_argument_checks(persistence):
    with pytest.raises(ValueError, match="forgetting"):
        AdaptiveLinearController(persistence, forgetting=1.5)
    with pytest.raises(ValueError, match="prior_frames"):
        AdaptiveLinearController(persistence, prior_frames=0)
    with pytest.raises(ValueError, match="learn_after"):
        AdaptiveLinearController(persistence, learn_after=5)


def test_bench_linear_times_every_linear_controller():
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "aocompanion.cli", "bench", "linear", "--quick", "--json"],
                         capture_output=True, text=True, check=True)
    res = json.loads(out.stdout)
    assert set(res) == {"_meta", "linear", "adaptive", "linear_noise_aware", "linear_spatiotemporal"}
    assert all(0 < r["p50_ms"] <= r["p99_ms"] for k, r in res.items() if k != "_meta")
    assert res["_meta"]["budget_ms"] == 1.25


def test_the_linear_controllers_run_under_the_watchdog(gemini, persistence):
    """Each new linear controller exposes ``predicted_slopes`` the watchdog checks; a sane one
    (persistence-like taps) never trips it at magnitude 10, and a poisoned one trips at once."""
    from aocompanion.control.noise_aware_linear import NoiseAwareController, NoiseAwareLinearPredictor
    from aocompanion.control.spatiotemporal_linear import SpatioTemporalController, SpatioTemporalPredictor
    from aocompanion.control.watchdog import Watchdog

    params = SimParams.from_config(preset("gemini"), batch=2, seed=9, magnitude=10.0)
    w = torch.zeros(2 * 20 * 9, 2)
    w[38 * 9 + 4, 0] = w[39 * 9 + 4, 1] = 1.0
    make = {
        "adaptive": lambda: AdaptiveLinearController(persistence, forgetting=0.99, prior_frames=50.0),
        "noise_aware": lambda: NoiseAwareController(NoiseAwareLinearPredictor((8.0, 16.0), [persistence]),
                                                    params.magnitude),
        "spatiotemporal": lambda: SpatioTemporalController(SpatioTemporalPredictor(w, gemini.context.valid_subapertures)),
    }
    for name, ctrl in make.items():
        wd = Watchdog(ctrl())
        gemini.run(params, wd, steps=40, burn_in=5, record_frames=[])
        assert not wd.events, (name, wd.events)
    bad = SpatioTemporalController(SpatioTemporalPredictor(w * float("nan"), gemini.context.valid_subapertures))
    wd = Watchdog(bad)
    ds = gemini.run(params, wd, steps=20, burn_in=5, record_frames=[])
    assert {e[2] for e in wd.events} == {"non-finite output"} and bool(torch.isfinite(torch.as_tensor(ds.rms_nm.values)).all())


def test_photon_starved_simulations_keep_the_batch_fit(gemini, persistence):
    """``adapt``: a simulation below the flux threshold never moves off the batch filters (the
    closed-loop refit is not trusted there); the others do."""
    from aocompanion.control.adaptive_linear import adapt_from_photons

    params = SimParams.from_config(preset("gemini"), batch=2, seed=4, magnitude=torch.tensor([8.0, 18.0]))
    adapt = adapt_from_photons(gemini.photons_per_subaperture(params.magnitude))
    assert adapt.tolist() == [True, False]
    ctrl = AdaptiveLinearController(persistence, forgetting=0.99, prior_frames=50.0, adapt=adapt)
    gemini.run(params, ctrl, steps=40, burn_in=5, record_frames=[])
    assert torch.equal(ctrl.w[1], persistence.weights)
    assert not torch.equal(ctrl.w[0], persistence.weights)
    with pytest.raises(ValueError, match="adapt"):
        gemini.run(params.select([0]), AdaptiveLinearController(persistence, adapt=adapt), steps=5, burn_in=1)


def _run_updates(ctrl, a, H, lead):
    ctrl.start(a[:, :H + lead])
    for t in range(H + lead - 1, a.shape[1]):
        ctrl.update(a[:, t - lead - H + 1:t - lead + 1].transpose(1, 2), a[:, t])


def test_validated_trust_uses_the_refit_only_where_it_predicts_better():
    """trust='validated': per mode, the refit predicts once its averaged a-priori error on the
    telemetry is below the batch fit's. From a useless batch fit (zeros) on AR(2) data every
    mode switches to the refit; from the least-squares fit of the same data (the best a
    linear filter can do) the short-memory refit (lambda 0.95, memory 20 frames, noisier) does
    not beat it on most modes."""
    H, lead, K = 6, 2, 8
    basis = torch.eye(K, dtype=torch.float64)
    a = _ar2(3000, K, seed=4)
    zero = AdaptiveLinearController(LinearPredictor(basis, torch.zeros(K, H, dtype=torch.float64), history=H, lead=lead),
                                    forgetting=0.99, prior_frames=1.0)
    zero.w0 = zero.w0.double()  # the predictor stores float32 taps; this test runs in float64
    zero.w = zero.w0.unsqueeze(0).clone()
    _run_updates(zero, a, H, lead)
    assert (zero.err_refit < zero.err_batch).all()
    torch.testing.assert_close(zero.filters(), zero.w)
    # the least-squares fit of the whole record as the batch fit
    xs = torch.stack([a[0, t - lead - H + 1:t - lead + 1] for t in range(H + lead - 1, a.shape[1])])  # [N, H, K]
    ys = a[0, H + lead - 1:]
    w_ls = torch.stack([torch.linalg.lstsq(xs[:, :, k], ys[:, k]).solution for k in range(K)])
    good = AdaptiveLinearController(LinearPredictor(basis, w_ls, history=H, lead=lead), forgetting=0.95, prior_frames=1.0)
    good.w0 = good.w0.double()
    good.w = good.w0.unsqueeze(0).clone()
    _run_updates(good, a, H, lead)
    use = good.err_refit < good.err_batch
    assert use.sum() <= K // 4, use
    f = good.filters()
    torch.testing.assert_close(f[~use], good.w0.expand_as(f)[~use])
    torch.testing.assert_close(f[use], good.w[use])
    # 'always' predicts with the refit whatever its errors
    good.trust = "always"
    torch.testing.assert_close(good.filters(), good.w)


def test_trust_is_checked():
    with pytest.raises(ValueError, match="trust = 'sometimes' is not one of validated, always"):
        AdaptiveLinearController(LinearPredictor(torch.eye(2), torch.zeros(2, 4), history=4, lead=2), trust="sometimes")
