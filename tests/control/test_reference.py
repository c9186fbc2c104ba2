"""The reference controllers of the error budget: dm-best-fit (F+ Phi), oracle (M s*) and the
lagged oracle (M s* after the loop's delay), issue 13 part 1."""

from __future__ import annotations

import pytest
import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.reference import DMBestFit, LaggedOracle, Oracle
from aocompanion.sim.config import preset
from aocompanion.sim.params import SimParams


class Recording:
    """Wraps a controller and keeps the command it returns at every frame."""

    def __init__(self, inner):
        self.inner, self.name, self.latency = inner, inner.name, inner.latency
        self.commands: list[torch.Tensor] = []

    def reset(self, context, batch):
        self.inner.reset(context, batch)

    def step(self, obs):
        c = self.inner.step(obs)
        self.commands.append(c.clone())
        return c


def test_the_lagged_oracle_applies_the_oracles_command_d_frames_later(gemini):
    params = SimParams.from_config(preset("gemini"), batch=2, seed=5)
    oracle, lagged = Recording(Oracle()), Recording(LaggedOracle())
    gemini.run(params, oracle, steps=12, burn_in=2, record_frames=[])
    gemini.run(params, lagged, steps=12, burn_in=2, record_frames=[])
    d = gemini.context.loop_delay
    assert d == 2
    for t in range(d):
        assert torch.equal(lagged.commands[t], torch.zeros_like(lagged.commands[t]))
    for t in range(d, 12):  # the same atmosphere, so the same s*: bit for bit
        assert torch.equal(lagged.commands[t], oracle.commands[t - d])


def test_a_lagged_oracle_without_lag_is_the_oracle(gemini):
    params = SimParams.from_config(preset("gemini"), batch=2, seed=1)
    a = gemini.run(params, Oracle(), steps=10, burn_in=2, record_frames=[])
    b = gemini.run(params, LaggedOracle(lag_frames=0), steps=10, burn_in=2, record_frames=[])
    assert torch.equal(torch.as_tensor(a.rms_nm.values), torch.as_tensor(b.rms_nm.values))
    with pytest.raises(ValueError, match="lag_frames"):
        LaggedOracle(lag_frames=-1)


def test_the_dm_best_fit_leaves_the_least_residual(gemini):
    """F+ Phi is the least-squares DM fit over the pupil, so no other command (M s* included)
    leaves less residual variance; the science metric weights the pupil as the fit does up to
    its grey edge, hence the mean over frames rather than frame by frame."""
    params = SimParams.from_config(preset("gemini"), batch=3, seed=2)
    fit = gemini.run(params, DMBestFit(), steps=30, burn_in=5, record_frames=[])
    ora = gemini.run(params, Oracle(), steps=30, burn_in=5, record_frames=[])
    v_fit = (fit.rms_nm.values[:, 5:] ** 2).mean(1)
    v_ora = (ora.rms_nm.values[:, 5:] ** 2).mean(1)
    assert (v_fit < v_ora).all(), (v_fit, v_ora)
    assert (fit.strehl_k.values > ora.strehl_k.values).all()


@pytest.mark.slow
def test_lagged_oracle_strehl_between_integrator_and_oracle_and_the_lag_grows_with_wind(gemini):
    """Issue 13, must-show 1: at magnitude 8 with Table-1 means the lagged oracle lies between the
    integrator and the oracle and within 0.01 of the oracle (measured 0.911 vs 0.913 on these
    seeds: the servo lag costs little at the paper's winds); with winds x 5 (25, 50, 125 m/s) it
    falls below the oracle by more than 0.03 (measured 0.846 vs 0.909)."""
    cfg = preset("gemini")
    base = SimParams.from_config(cfg, batch=4, seed=0)

    def strehl(ctrl, params):
        return float(gemini.run(params, ctrl, steps=500, burn_in=100, record_frames=[]).strehl_k.mean())

    s_int, s_lag, s_ora = (strehl(c, base) for c in (POLIntegrator(0.35), LaggedOracle(), Oracle()))
    assert s_int < s_lag < s_ora and s_ora - s_lag < 0.01, (s_int, s_lag, s_ora)
    fast = base.replace(wind_speed_mps=torch.tensor([25.0, 50.0, 125.0], dtype=torch.float64))
    s_lag5, s_ora5 = strehl(LaggedOracle(), fast), strehl(Oracle(), fast)
    assert s_ora5 - s_lag5 > 0.03, (s_lag5, s_ora5)


@pytest.mark.parametrize("controller", ["lagged-oracle", "dm-best-fit"])
def test_simulate_runs_the_references_with_and_without_noise(controller, capsys):
    import json

    from aocompanion.cli import main

    for extra in ([], ["--no-noise"]):
        assert main(["simulate", "--controller", controller, "--steps", "8", "--burn-in", "2", "--json", *extra]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["controller"] == controller and 0 < out["strehl_k"] <= 1 and out["noise"] == (not extra)


def test_the_error_budget_terms_telescope_to_the_integrator(gemini):
    """The five terms add up to the integrator's residual variance and Strehl loss (by
    construction, to rounding); each run adds a cause, so on these seeds every term but the
    noise one (which can be either sign at bright magnitudes) is positive, and the runs'
    Strehls fall in order."""
    import numpy as np

    from aocompanion.paper.error_budget import RUNS, budget_runs, decompose, removable_fraction

    params = SimParams.from_config(preset("gemini"), batch=2, seed=3, magnitude=15.0)
    runs = budget_runs(gemini, params, steps=60, burn_in=20)
    terms = decompose(runs)
    total = terms.var_nm2.sum("term").values
    np.testing.assert_allclose(total, runs.residual_var_nm2.sel(run="integrator").values, rtol=1e-12)
    np.testing.assert_allclose(terms.strehl.sum("term").values,
                               1 - runs.strehl_k.sel(run="integrator").values, rtol=1e-12)
    for t in ("fitting", "reconstruction", "temporal", "measurement"):
        assert (terms.var_nm2.sel(term=t).values > 0).all(), (t, terms.var_nm2.sel(term=t).values)
    assert (terms.var_nm2.sel(term="noise").values > 0).all()  # magnitude 15: 3.4 photons/subap/frame
    s = runs.strehl_k.mean("sim").sel(run=list(RUNS)).values
    assert (np.diff(s) < 0).all(), s
    assert float(removable_fraction(runs.strehl_k.sel(run="integrator").mean(), runs)) == 0
    assert float(removable_fraction(runs.strehl_k.sel(run="dm-best-fit").mean(), runs)) == 1
