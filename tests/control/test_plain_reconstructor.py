"""The paper's classical loop (the plain pseudo-inverse of D) and persistence.

Both are checked against an independent construction, bit for bit: the wrapped integrator
against a system *configured* with the plain reconstructor (its calibration builds M itself),
persistence against a controller that commands M times the newest POL slopes.
"""

from __future__ import annotations

import numpy as np
import torch

from aocompanion.control.integrator import Persistence, POLIntegrator
from aocompanion.control.plain_reconstructor import PlainReconstructor
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.calibration import PLAIN_MAX_CONDITION, plain_command_matrix
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams

PLAIN = {"dm.weak_actuators": "none", "calibration.filter_waffle": False,
         "calibration.max_condition": PLAIN_MAX_CONDITION}


def test_plain_command_matrix_is_the_calibration_of_the_plain_configuration(gemini):
    plain_system = AOSystem.cached(gemini.cfg.with_overrides(PLAIN))
    assert torch.equal(plain_system.calibration.interaction_matrix, gemini.calibration.interaction_matrix)
    M = plain_command_matrix(gemini.calibration.interaction_matrix)
    assert torch.equal(M, plain_system.calibration.command_matrix)
    # every actuator free and every mode inverted: M D = I on the actuators (to float32 rounding
    # amplified by D's condition number, ~310)
    D = gemini.calibration.interaction_matrix
    assert plain_system.calibration.n_modes_kept == D.shape[1]
    assert torch.allclose(M @ D, torch.eye(D.shape[1]), atol=1e-3)
    # the regularised M slaves and filters: it differs, and controls fewer modes
    assert gemini.calibration.n_modes_kept < D.shape[1]
    assert not torch.allclose(M, gemini.calibration.command_matrix, atol=1e-3)


def test_wrapped_integrator_is_the_loop_of_the_plain_configuration(gemini):
    p = SimParams.concat([SimParams.from_config(gemini.cfg, batch=1, seed=7, magnitude=m) for m in (9.0, 15.0)])
    kw = dict(steps=120, burn_in=40, record_frames=[])
    wrapped = gemini.run(p, PlainReconstructor(POLIntegrator(0.35)), **kw)
    configured = AOSystem.cached(gemini.cfg.with_overrides(PLAIN)).run(p, POLIntegrator(0.35), **kw)
    for v in ("strehl_k", "rms_nm", "command_max_nm"):
        np.testing.assert_array_equal(wrapped[v].values, configured[v].values, err_msg=v)
    regularised = gemini.run(p, POLIntegrator(0.35), **kw)
    assert not np.array_equal(wrapped.rms_nm.values, regularised.rms_nm.values)


class _CopyNewest:
    """u(t) = M s_pol(t), written out (the definition persistence must equal)."""

    latency = None
    name = "copy"

    def reset(self, context, batch):
        self.M = context.command_matrix

    def step(self, obs):
        return matmul_right(obs.pol_slopes, self.M.T)


def test_persistence_commands_the_newest_pol_slopes(gemini):
    p = SimParams.from_config(gemini.cfg, batch=2, seed=11, magnitude=10.0)
    kw = dict(steps=100, burn_in=50, record_frames=[], switch_frame=50)
    a = gemini.run(p, Persistence(), warmup=POLIntegrator(0.35), **kw)
    b = gemini.run(p, _CopyNewest(), warmup=POLIntegrator(0.35), **kw)
    np.testing.assert_array_equal(a.rms_nm.values, b.rms_nm.values)
    np.testing.assert_array_equal(a.strehl_k.values, b.strehl_k.values)


def test_the_wrapper_passes_the_controllers_attributes_through():
    inner = POLIntegrator(0.5)
    w = PlainReconstructor(inner)
    assert w.gain == 0.5 and w.latency is None and w.warm_start == inner.warm_start
    assert "plain pseudo-inverse" in w.identity()
