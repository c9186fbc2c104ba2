"""The classical pseudo-open-loop (POL) integrator: u(t) = (1 - g) u(t-1) + g M s_pol(t)."""

from __future__ import annotations

import torch

from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Observation


class POLIntegrator:
    """Leaky-in-form POL integrator (design §2), gain g in (0, 2)."""

    latency = None

    def __init__(self, gain: float = 0.35, command_matrix: torch.Tensor | None = None) -> None:
        if not (0.0 < float(gain) < 2.0):
            raise ValueError(f"gain = {gain!r} is outside the accepted range (0, 2)")
        self.gain = float(gain)
        self.name = f"integrator(g={self.gain:g})"
        self._M_override = command_matrix
        self.u: torch.Tensor | None = None

    def reset(self, context: ControlContext, batch: int) -> None:
        self.M = context.command_matrix if self._M_override is None else self._M_override.to(context.device)
        self.u = torch.zeros(batch, context.n_actuators, device=context.device)

    def warm_start(self, command: torch.Tensor) -> None:
        """Continue from a given command [B, n_act] (used when taking over a loop)."""
        self.u = command.clone()

    def step(self, obs: Observation) -> torch.Tensor:
        g = self.gain
        self.u = (1 - g) * self.u + g * matmul_right(obs.pol_slopes, self.M.T)
        return self.u


class Persistence(POLIntegrator):
    """Persistence, ŝ(t+2) = s_pol(t): the command is M times the newest POL slopes.

    In a POL loop that is the integrator at gain 1, u(t) = 0·u(t-1) + M s_pol(t), and the same
    bits (0·u is 0 and 1·x is x for finite values). A predictor that has learned nothing beyond
    copying its newest frame (a paper-skip network at its initialisation) is this controller; a
    network's gain counts as prediction only where it beats it and the optimised-gain integrator.
    """

    def __init__(self, command_matrix: torch.Tensor | None = None) -> None:
        super().__init__(1.0, command_matrix)
        self.name = "persistence"
