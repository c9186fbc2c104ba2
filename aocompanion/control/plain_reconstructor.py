"""Any controller driven through the plain pseudo-inverse of D instead of the regularised M.

The paper's classical loop reconstructs with a plain pseudo-inverse (every actuator free, waffle
kept); ours slaves the weakly seen actuators and filters waffle (design §1). Wrapping a
controller in :class:`PlainReconstructor` hands it a :class:`~aocompanion.sim.protocol.ControlContext`
whose ``command_matrix`` is :func:`~aocompanion.sim.calibration.plain_command_matrix` of the
system's interaction matrix, so the POL integrator and the networks, which output slopes,
can be compared on the reconstructor the paper's numbers were measured with. The system
itself (D, the POL slopes, the mirror) is unchanged.

A modal linear predictor predicts only the modes of the regularised M's row space and refuses
this matrix (its ``reset`` checks that its basis spans the command matrix).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from aocompanion.sim.calibration import plain_command_matrix
from aocompanion.sim.protocol import ControlContext, Controller, Observation


class PlainReconstructor:
    """``controller`` with M = D+ (the plain pseudo-inverse); everything else is the controller's.

    Attributes not set here (``latency``, ``warm_start``, ``predicted_slopes``, ``gain``, ...)
    are the wrapped controller's.
    """

    def __init__(self, controller: Controller, name: str | None = None) -> None:
        self.controller = controller
        self.name = name or f"{getattr(controller, 'name', type(controller).__name__)}, plain D+"
        self._plain: tuple[torch.Tensor, torch.Tensor] | None = None  # (D, D+) of the last context

    def __getattr__(self, key):
        # only reached for names not found on the wrapper itself
        if key == "controller":
            raise AttributeError(key)
        return getattr(self.controller, key)

    def command_matrix(self, context: ControlContext) -> torch.Tensor:
        """D+ [n_act, n_slopes] of ``context``'s interaction matrix (computed once per system)."""
        D = context.interaction_matrix
        if self._plain is None or self._plain[0] is not D:
            self._plain = (D, plain_command_matrix(D).to(context.device))
        return self._plain[1]

    def reset(self, context: ControlContext, batch: int) -> None:
        self.controller.reset(replace(context, command_matrix=self.command_matrix(context)), batch)

    def step(self, obs: Observation) -> torch.Tensor:
        return self.controller.step(obs)

    def identity(self) -> str:
        inner = getattr(self.controller, "identity", None)
        base = inner() if callable(inner) else getattr(self.controller, "name", type(self.controller).__name__)
        return f"{base} through the plain pseudo-inverse of D"


__all__ = ["PlainReconstructor"]
