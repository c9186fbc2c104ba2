"""Reference controllers: ``oracle`` (the fitting-error limit) and ``open`` (no correction)."""

from __future__ import annotations

import torch

from ..batching import matmul_right
from .base import ControlContext, Observation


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


class OpenLoop:
    """No correction: the mirror stays flat."""

    name = "open"
    latency = None

    def reset(self, context: ControlContext, batch: int) -> None:
        self.zero = torch.zeros(batch, context.n_actuators, device=context.device)

    def step(self, obs: Observation) -> torch.Tensor:
        return self.zero
