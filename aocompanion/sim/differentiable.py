"""The closed loop with gradients: a loss over K frames differentiated with respect to the
controller's parameters, through the DM surface, the residual phase, the Shack–Hartmann spots
and thresholded centre-of-gravity centroids, the POL reconstruction and the controller's own
history or state (closed-loop training).

It runs the frame of :meth:`AOSystem.run` — the simulator's own loop state and frame function
(``sim.loop._LoopState.step``) — with autograd on for the frames it differentiates and nothing
recorded; :meth:`AOSystem.run` itself stays as it is
(no_grad, compiled kernels, batch-invariant). The compiled kernels take their eager path when
autograd is on (``kernels._Fused``), so the two agree to float32 rounding, not bit for bit.

What carries no gradient, and why:

- the atmosphere: the controller does not change it;
- the photon noise. Photon counts are integers, so ``d counts / d image`` does not exist. The
  estimator is straight-through on the expectation: the forward pass uses the same Poisson
  counts as :meth:`AOSystem.run` (same seeds, same uniforms), the backward pass the gradient
  of their mean, ``counts = N·img + (counts − N·img).detach()`` — in
  :meth:`ShackHartmann.measure` itself, which returns the counts unchanged when nothing needs a
  gradient, so the loop here calls the WFS as :meth:`AOSystem.run` does. Why this one: the
  centre-of-gravity is nearly linear in the counts, so the gradient of the mean image is the
  gradient of the mean slope to first order, it is unbiased where the noise is additive, and
  it costs nothing; the score-function (REINFORCE) term it drops — how a change of the spot
  changes the Poisson law itself — has zero mean for an unbiased centroid and a variance
  that grows with the photon count, which would drown the signal at the bright end. (A
  reparameterised Gaussian approximation would need ~N > 10 photons per pixel, false at the
  faint end where closed-loop training matters most.)

The loss is the mean over the window's frames and simulations of the residual phase variance
at the science wavelength (rad², ``ScienceCamera.residual``): −log of the Maréchal Strehl,
optionally plus ``command_penalty`` × the mean squared command (nm²).

Float64: :func:`in_dtype` casts a system's tensors, so a gradient check against finite
differences can run in double precision (``tests/sim/test_differentiable.py``).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from aocompanion.sim.loop import AOSystem, _LoopState
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import Controller
from aocompanion.sim.switch import Switched


@dataclass
class Rollout:
    """What a differentiable rollout returns.

    loss : scalar, differentiable: mean residual phase variance (rad² at the science
        wavelength) over the window's frames and simulations (+ the command penalty).
    phase_var_rad2 : [B, K] the window's per-frame residual phase variance (detached).
    strehl_marechal : [B] exp(−mean variance) over the window (detached).
    """

    loss: torch.Tensor
    phase_var_rad2: torch.Tensor
    strehl_marechal: torch.Tensor


def in_dtype(system: AOSystem, dtype: torch.dtype) -> AOSystem:
    """A copy of ``system`` whose floating-point tensors (WFS, DM, calibration, science camera,
    control context) are ``dtype``; the original is untouched. For gradient checks in float64."""

    def cast(obj):
        new = copy.copy(obj)
        for k, v in vars(obj).items():
            if isinstance(v, torch.Tensor) and v.is_floating_point():
                setattr(new, k, v.to(dtype))
        return new

    out = copy.copy(system)
    out.pupil = system.pupil.to(dtype)
    for name in ("wfs", "dm", "science"):
        setattr(out, name, cast(getattr(system, name)))
    cal = system.calibration
    out.calibration = dataclasses.replace(cal, **{f.name: getattr(cal, f.name).to(dtype) for f in dataclasses.fields(cal)
                                                  if isinstance(getattr(cal, f.name), torch.Tensor)
                                                  and getattr(cal, f.name).is_floating_point()})
    out.context = dataclasses.replace(system.context, interaction_matrix=out.calibration.interaction_matrix,
                                      command_matrix=out.calibration.command_matrix)
    return out


def rollout(system: AOSystem, params: SimParams, controller: Controller, frames: int, *,
            settle_frames: int = 0, switch_frame: int | None = None, warmup: Controller | None = None,
            noise: bool = True, command_penalty: float = 0.0, dtype: torch.dtype | None = None) -> Rollout:
    """Run B closed loops for ``switch_frame + settle_frames + frames`` frames and return the
    loss over the last ``frames`` (module docstring), differentiable in ``controller``'s
    parameters: through the commands it issued from ``delay`` frames before the window on,
    which are those on the mirror during it.

    The first frames run without gradient: ``warmup`` (every experiment's is the POL integrator
    at the configuration's gain; required when ``switch_frame`` > 0) until ``switch_frame``
    (default: the configuration's burn-in),
    then ``controller`` for ``settle_frames``, so the window starts from a closed-loop state of
    the controller's own (truncated back-propagation: the state entering the window is a
    constant). ``dtype``: the arithmetic of the optics (default: the system's, float32).
    """
    if frames < 1:
        raise ValueError(f"frames = {frames} must be >= 1")
    if settle_frames < 0:
        raise ValueError(f"settle_frames = {settle_frames} must be >= 0")
    if not command_penalty >= 0:
        raise ValueError(f"command_penalty = {command_penalty!r} must be >= 0")
    cfg = system.cfg
    switch_frame = cfg.loop.burn_in_frames if switch_frame is None else int(switch_frame)
    if switch_frame < 0:
        raise ValueError(f"switch_frame = {switch_frame} must be >= 0")
    delay = controller.latency if controller.latency is not None else cfg.loop.delay_frames
    if delay < 1:
        raise ValueError("the differentiable loop runs controllers with a loop delay >= 1 frame")
    if switch_frame > 0 and warmup is None:
        raise ValueError(f"switch_frame = {switch_frame}: the frames before it need a warmup controller "
                         f"(e.g. POLIntegrator(cfg.loop.gain)), or switch_frame = 0")
    ctrl = Switched(warmup, controller, switch_frame) if switch_frame > 0 else controller
    ctrl.reset(system.context, params.batch)
    start = switch_frame + settle_frames
    # the simulator's own loop state and frame (AOSystem.run's), nothing recorded
    state = _LoopState(system, params, steps=start + frames, burn_in=start, record=np.array([], dtype=int),
                       delay=delay, psd=False, wind_changes=None, noise=noise,
                       dtype=dtype or system.calibration.interaction_matrix.dtype)
    variances, penalties = [], []
    for t in range(start + frames):
        # the commands on the mirror at frames start .. start + delay - 1 left the controller
        # ``delay`` frames earlier: its steps keep their graph from then, the loss from start
        with torch.no_grad():
            phi = state.phase(t)
        with torch.set_grad_enabled(t >= start - delay):
            # differentiable in the residual, photon noise straight-through (ShackHartmann.measure)
            f = state.step(t, ctrl, phi)
            if t >= start:
                variances.append(f.phase_var_rad2)
                if command_penalty:
                    penalties.append(f.command.pow(2).mean(-1))
    var = torch.stack(variances, dim=1)  # [B, K]
    loss = var.mean()
    if command_penalty:
        loss = loss + command_penalty * torch.stack(penalties, dim=1).mean()
    return Rollout(loss, var.detach(), torch.exp(-var.detach().mean(1)))
