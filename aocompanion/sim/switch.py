"""Run one controller first and hand the loop to another at a given frame (design §2: the
integrator for the first 100 frames, then the predictor). Both see every observation, so
the second has its history when it takes over.

A controller may have ``observe(obs)``: take in an observation without computing a command
(a dense network's history needs only the frames, not a forward pass). Before the switch the
second controller's commands are thrown away, so it is shown them that way where it can be;
``AOSystem.run_forked`` does the same, so that the two paths agree bit for bit."""

from __future__ import annotations

import torch

from aocompanion.sim.protocol import ControlContext, Controller, Observation


class Switched:
    def __init__(self, first: Controller, second: Controller, switch_frame: int) -> None:
        if switch_frame < 0:
            raise ValueError(f"switch_frame = {switch_frame} must be >= 0")
        check_same_latency(first, second)
        self.first, self.second, self.switch_frame = first, second, int(switch_frame)
        self.latency = first.latency
        self.name = switched_name(first, second, switch_frame)

    def reset(self, context: ControlContext, batch: int) -> None:
        self.first.reset(context, batch)
        self.second.reset(context, batch)

    def step(self, obs: Observation) -> torch.Tensor:
        a = self.first.step(obs)
        if obs.frame < self.switch_frame:
            watch(self.second, obs)
            return a
        return self.second.step(obs)


def watch(controller: Controller, obs: Observation) -> None:
    """Show ``controller`` an observation whose command will not be used: ``observe`` where it
    has one, else ``step`` with the command thrown away (a stateful controller, such as a
    ConvLSTM or a recursive fit, must still run)."""
    observe = getattr(controller, "observe", None)
    if observe is not None:
        observe(obs)
    else:
        controller.step(obs)


def check_same_latency(first: Controller, second: Controller) -> None:
    """ValueError unless the two controllers of a switch have the same latency. None (the
    loop's delay) and 0 (no delay: the oracle) are different latencies."""
    if first.latency != second.latency:
        raise ValueError(f"both controllers of a switch must have the same latency "
                         f"({first.name!r}: {first.latency}, {second.name!r}: {second.latency})")


def switched_name(first: Controller, second: Controller, switch_frame: int) -> str:
    return f"{second.name} (after {first.name} until frame {switch_frame})"
