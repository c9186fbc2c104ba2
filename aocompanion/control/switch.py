"""Run one controller first and hand the loop to another at a given frame (SPEC §2: the
integrator for the first 100 frames, then the predictor). Both see every observation, so
the second has its history when it takes over."""

from __future__ import annotations

import torch

from .base import ControlContext, Controller, Observation


class Switched:
    def __init__(self, first: Controller, second: Controller, switch_frame: int) -> None:
        if switch_frame < 0:
            raise ValueError(f"switch_frame = {switch_frame} must be >= 0")
        if (first.latency or None) != (second.latency or None):
            raise ValueError("both controllers of a switch must have the same latency")
        self.first, self.second, self.switch_frame = first, second, int(switch_frame)
        self.latency = first.latency
        self.name = f"{second.name} (after {first.name} until frame {switch_frame})"

    def reset(self, context: ControlContext, batch: int) -> None:
        self.first.reset(context, batch)
        self.second.reset(context, batch)

    def step(self, obs: Observation) -> torch.Tensor:
        a = self.first.step(obs)
        b = self.second.step(obs)
        return a if obs.frame < self.switch_frame else b
