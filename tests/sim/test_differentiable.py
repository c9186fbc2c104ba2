"""The differentiable closed loop (issue 14): gradients through the DM, the residual, the
Shack–Hartmann spots and centroids, the POL reconstruction and the controller's history agree
with finite differences, and the forward pass is the simulator's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.trainable_linear import TappedPOLController
from aocompanion.sim import differentiable as DL
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams

TINY = {"telescope.diameter_m": 2.0, "wfs.n_subapertures": 4, "dm.n_actuators": 5}


@pytest.fixture(scope="module")
def tiny():
    return AOSystem(preset("gemini", TINY))


def test_gradient_matches_central_finite_differences_in_float64(tiny):
    """A 2 m telescope, 4x4 subapertures, diffractive SH spots with thresholded CoG, photon
    noise off, a 3-tap POL controller taking over from the integrator at frame 5, loss over
    the next 6 frames: autograd against central differences (step 1e-5 on taps of ~0.3) to
    1e-3 relative (issue 14; measured ~1e-10: float64 rounding, no kink crossed)."""
    s64 = DL.in_dtype(tiny, torch.float64)
    params = SimParams.from_config(tiny.cfg, batch=2, seed=3, magnitude=10.0)
    ctrl = TappedPOLController(history=3, gain=0.5).double()
    base = ctrl.taps.detach().clone()

    def loss(taps):
        with torch.no_grad():
            ctrl.taps.copy_(taps)
        return DL.rollout(s64, params, ctrl, frames=6, switch_frame=5, warmup=POLIntegrator(0.35), noise=False, dtype=torch.float64).loss

    ctrl.zero_grad()
    loss(base).backward()
    grad = ctrl.taps.grad.clone()
    eps = 1e-5
    fd = torch.stack([(loss(base + eps * e) - loss(base - eps * e)).detach() / (2 * eps)
                      for e in torch.eye(3, dtype=torch.float64)])
    assert (grad.abs() > 1e-3).all()  # a gradient worth checking
    torch.testing.assert_close(grad, fd, rtol=1e-3, atol=0.0)


def test_forward_pass_is_the_simulators(tiny, monkeypatch):
    """With photon noise on, the rollout's per-frame residual phase variance is the one
    AOSystem.run reports for the same controller and seeds, to the rounding of the run's record
    (an RMS in nm, squared and converted back here: a few float32 ulps, so 1e-6). Both run the kernels
    eagerly (AOC_COMPILE=0): the frame function is the subject here, and compiling the kernels
    for this system's shapes would cost most of the file's time; the compiled kernels' agreement
    with the eager ones is tests/sim/test_kernels.py's."""
    monkeypatch.setenv("AOC_COMPILE", "0")
    cfg = tiny.cfg
    params = SimParams.from_config(cfg, batch=2, seed=11, magnitude=12.0)
    from aocompanion.control.integrator import POLIntegrator

    steps, switch = 30, 10
    ds = tiny.run(params, TappedPOLController(history=3), steps=steps, burn_in=5, warmup=POLIntegrator(0.35),
                  switch_frame=switch, record_frames=[])
    var_run = (ds.rms_nm.values * float(tiny.science.rad_per_nm)) ** 2  # [B, frames] rad^2
    with torch.no_grad():
        r = DL.rollout(tiny, params, TappedPOLController(history=3), frames=steps - switch, switch_frame=switch,
                       warmup=POLIntegrator(0.35))
    np.testing.assert_allclose(r.phase_var_rad2.numpy(), var_run[:, switch:], rtol=1e-6)


def test_gradients_reach_the_controller_with_photon_noise(tiny):
    """Straight-through photon noise: the loss is differentiable with noise on, and the
    gradient is finite and non-zero."""
    params = SimParams.from_config(tiny.cfg, batch=2, seed=5, magnitude=14.0)
    ctrl = TappedPOLController(history=3)
    DL.rollout(tiny, params, ctrl, frames=5, switch_frame=5, warmup=POLIntegrator(0.35), noise=True).loss.backward()
    assert torch.isfinite(ctrl.taps.grad).all() and ctrl.taps.grad.abs().sum() > 0


def test_bad_arguments_are_named(tiny):
    params = SimParams.from_config(tiny.cfg, batch=1)
    with pytest.raises(ValueError, match="frames = 0 must be >= 1"):
        DL.rollout(tiny, params, TappedPOLController(), frames=0)
    with pytest.raises(ValueError, match="settle_frames = -1"):
        DL.rollout(tiny, params, TappedPOLController(), frames=2, settle_frames=-1)
