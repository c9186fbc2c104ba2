"""The controller protocol shared by the simulator loop and every controller.

Timeline (design §2): at frame t the loop measures the POL slopes s(t) and calls
``controller.step(obs)``; the returned command is on the mirror from frame
``t + controller.latency`` (``None`` means the loop's servo delay, 2 frames by default).
A controller with ``latency == 0`` (the oracle) is called *before* the measurement, so
``obs.pol_slopes`` is ``None`` for it and it may only use privileged truth such as
``obs.best_fit_slopes``.

Units: slopes in arcsec of wavefront tilt (x then y over the valid subapertures),
commands in nm of optical path difference per controlled actuator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch


def slopes_to_maps(slopes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[..., n_slopes] slope vectors (x block then y block, valid subapertures in row-major
    order of ``mask`` [n, n] bool) -> [..., 2, n, n] maps, zeros off the mask."""
    mask = mask.to(torch.bool)
    n_valid = int(mask.sum())
    if slopes.shape[-1] != 2 * n_valid:
        raise ValueError(f"slopes have {slopes.shape[-1]} entries, the mask has 2 x {n_valid} valid slopes")
    out = slopes.new_zeros(*slopes.shape[:-1], 2, *mask.shape)
    flat = out.reshape(*slopes.shape[:-1], 2, -1)
    idx = mask.reshape(-1).nonzero().squeeze(-1).to(slopes.device)
    x = slopes[..., :n_valid]
    y = slopes[..., n_valid:]
    flat = flat.index_copy(-1, idx, torch.stack([x, y], dim=-2))
    return flat.reshape(out.shape)


def maps_to_slopes(maps: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[..., 2, n, n] maps -> [..., n_slopes] vectors on ``mask`` [n, n] (x block then y block;
    the inverse of ``slopes_to_maps``)."""
    flat = maps.reshape(*maps.shape[:-2], -1)[..., mask.to(torch.bool).reshape(-1)]
    return torch.cat([flat[..., 0, :], flat[..., 1, :]], dim=-1)


@dataclass(frozen=True)
class ControlContext:
    """What a controller may know about the system it drives.

    Attributes
    ----------
    interaction_matrix : [n_slopes, n_act] float32, arcsec per nm (D).
    command_matrix : [n_act, n_slopes] float32, nm per arcsec (M, the regularised inverse of D).
    valid_subapertures : [n_sub, n_sub] bool; True where the subaperture is used.
    loop_delay : frames between a measurement and its command reaching the mirror.
    frame_rate_hz : loop rate.
    device : where the simulation tensors live.
    """

    interaction_matrix: torch.Tensor
    command_matrix: torch.Tensor
    valid_subapertures: torch.Tensor
    loop_delay: int
    frame_rate_hz: float
    device: torch.device

    @property
    def n_slopes(self) -> int:
        return int(self.interaction_matrix.shape[0])

    @property
    def n_actuators(self) -> int:
        return int(self.interaction_matrix.shape[1])

    def slopes_to_maps(self, slopes: torch.Tensor) -> torch.Tensor:
        """[..., n_slopes] slope vectors -> [..., 2, n_sub, n_sub] maps, zeros off the mask."""
        return slopes_to_maps(slopes, self.valid_subapertures)

    def maps_to_slopes(self, maps: torch.Tensor) -> torch.Tensor:
        """[..., 2, n_sub, n_sub] maps -> [..., n_slopes] vectors (x block then y block)."""
        return maps_to_slopes(maps, self.valid_subapertures)


@dataclass
class Observation:
    """What the loop hands a controller at frame ``frame``.

    pol_slopes : [B, n_slopes] POL slopes s(t) = s_res(t) + D c(t), arcsec; ``None`` for
        zero-latency controllers (called before the measurement).
    residual_slopes : [B, n_slopes] measured residual slopes, arcsec (``None`` as above).
    command : [B, n_act] command on the mirror during this frame, nm.
    best_fit_slopes : [B, n_slopes] noise-free s*(t) = D F+ Phi(t), arcsec. Privileged
        truth for zero-latency reference controllers (the oracle); the loop computes it only
        for them and for recorded frames, so other controllers may see ``None``.
    best_fit_command : [B, n_act] F+ Phi(t), nm: the DM's least-squares fit of the phase, the
        same privileged truth before the interaction and command matrices (``None`` as above).
    """

    frame: int
    pol_slopes: torch.Tensor | None
    residual_slopes: torch.Tensor | None
    command: torch.Tensor
    best_fit_slopes: torch.Tensor | None = None
    best_fit_command: torch.Tensor | None = None


@runtime_checkable
class Controller(Protocol):
    """A batched controller. ``step`` returns [B, n_act] commands in nm."""

    name: str
    latency: int | None

    def reset(self, context: ControlContext, batch: int) -> None:
        """Clear all state for a new run of ``batch`` independent simulations."""

    def step(self, obs: Observation) -> torch.Tensor:
        """Return the command for frame ``obs.frame + latency``."""
