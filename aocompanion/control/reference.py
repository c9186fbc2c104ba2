"""Reference controllers, the terms of the error budget, all with privileged truth:

- ``dm-best-fit``: F+ Phi(t) on the mirror at frame t — the DM fitting error alone;
- ``oracle``: M s*(t) = M D F+ Phi(t) at frame t — the fitting limit through the real command
  matrix (what a perfect, instantaneous wavefront sensor would give this reconstructor);
- ``lagged-oracle``: M s*(t - d), the oracle's command ``d`` frames late (the loop's servo
  delay): perfect measurement, real latency — the temporal error is its excess over the oracle;
- ``open``: no correction.
"""

from __future__ import annotations

import collections

import torch

from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Observation


class Oracle:
    """Puts M s*(t) on the mirror at frame t: no lag, no noise — the DM fitting limit
    through the real command matrix. Uses privileged truth (``obs.best_fit_slopes``)."""

    name = "oracle"
    latency = 0

    def reset(self, context: ControlContext, batch: int) -> None:
        self.M = context.command_matrix

    def step(self, obs: Observation) -> torch.Tensor:
        if obs.best_fit_slopes is None:
            raise RuntimeError("the oracle needs best_fit_slopes in its observation")
        return matmul_right(obs.best_fit_slopes, self.M.T)


class DMBestFit:
    """Puts F+ Phi(t) on the mirror at frame t: the DM's least-squares fit of the phase, no
    reconstructor, no lag, no noise — the fitting error term. Privileged truth
    (``obs.best_fit_command``)."""

    name = "dm-best-fit"
    latency = 0

    def reset(self, context: ControlContext, batch: int) -> None:
        pass

    def step(self, obs: Observation) -> torch.Tensor:
        if obs.best_fit_command is None:
            raise RuntimeError("dm-best-fit needs best_fit_command in its observation")
        return obs.best_fit_command


class LaggedOracle:
    """The oracle's command M s*(t) applied ``lag_frames`` later, at t + lag (default: the
    loop's servo delay): a perfect measurement with the real latency. Runs as a zero-latency
    controller (it sees s*(t) before frame t) and holds the commands itself; the first
    ``lag`` frames get a flat mirror, as a real loop's first frames do."""

    name = "lagged-oracle"
    latency = 0

    def __init__(self, lag_frames: int | None = None) -> None:
        if lag_frames is not None and not (isinstance(lag_frames, int) and lag_frames >= 0):
            raise ValueError(f"lag_frames = {lag_frames!r} must be an integer >= 0 (None: the loop's delay)")
        self.lag_frames = lag_frames

    def reset(self, context: ControlContext, batch: int) -> None:
        self.M = context.command_matrix
        self.lag = context.loop_delay if self.lag_frames is None else self.lag_frames
        zero = torch.zeros(batch, context.n_actuators, device=context.device)
        self.queue = collections.deque([zero] * self.lag)

    def step(self, obs: Observation) -> torch.Tensor:
        if obs.best_fit_slopes is None:
            raise RuntimeError("the lagged oracle needs best_fit_slopes in its observation")
        self.queue.append(matmul_right(obs.best_fit_slopes, self.M.T))
        return self.queue.popleft()


class OpenLoop:
    """No correction: the mirror stays flat."""

    name = "open"
    latency = None

    def reset(self, context: ControlContext, batch: int) -> None:
        self.zero = torch.zeros(batch, context.n_actuators, device=context.device)

    def step(self, obs: Observation) -> torch.Tensor:
        return self.zero
