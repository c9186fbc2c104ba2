"""A fixed linear temporal filter per spatial mode, used as a network's skip connection.

ŝ = Σ_k m_k Σ_j w_kj ⟨m_k, x_j⟩ over the last H input maps x_j (oldest first): project every
frame on K orthonormal spatial modes m_k ([2, n, n] maps), filter each mode's H-sample history
with its own taps w_k, and sum the modes back. With the modes and taps of a fitted linear MMSE
predictor (``aocompanion.control.linear.LinearPredictor.map_filter``) a network whose residual
head starts at zero *is* that predictor before training, and learns only what a linear filter
cannot do. Why: at the quick preset's widths and training length the networks do not learn the
noise averaging the linear predictor gets in closed form (README, "the faint end").

The filter is a pair of buffers, not parameters: it is saved in the state dict, and training
neither moves it nor is steered by the adversarial prior through it. The module knows nothing
about AO; any orthonormal map basis and taps will do.
"""

from __future__ import annotations

import torch
from torch import nn


def check_modal_skip(owner: str, skip: str, modes: object) -> None:
    """A config's ``modes`` is the modal skip's K: an integer >= 1 with skip 'modal', 0 without."""
    if skip == "modal":
        if not isinstance(modes, int) or isinstance(modes, bool) or modes < 1:
            raise ValueError(f"{owner}.modes must be an integer >= 1 with skip='modal', got {modes!r}")
    elif modes != 0:
        raise ValueError(f"{owner}.modes is the modal skip's mode count; with skip={skip!r} it must be 0, got {modes!r}")


class ModalFilter(nn.Module):
    """frames [B, H, 2, n, n] -> [B, 2, n, n]; ``modes`` [K, 2, n, n], ``taps`` [K, H] buffers
    (zero until :meth:`load_filter`, so an unloaded filter outputs zeros)."""

    def __init__(self, modes: int, history: int, n_sub: int) -> None:
        super().__init__()
        for name, value in (("modes", modes), ("history", history), ("n_sub", n_sub)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ModalFilter {name} must be an integer >= 1, got {value!r}")
        self.register_buffer("modes", torch.zeros(modes, 2, n_sub, n_sub))
        self.register_buffer("taps", torch.zeros(modes, history))

    def load_filter(self, modes: torch.Tensor, taps: torch.Tensor) -> None:
        """Copy a filter in: modes [K, 2, n, n] (orthonormal maps), taps [K, H] (oldest lag first)."""
        if tuple(modes.shape) != tuple(self.modes.shape):
            raise ValueError(f"modes must be {list(self.modes.shape)}, got {list(modes.shape)}")
        if tuple(taps.shape) != tuple(self.taps.shape):
            raise ValueError(f"taps must be {list(self.taps.shape)}, got {list(taps.shape)}")
        with torch.no_grad():
            self.modes.copy_(modes)
            self.taps.copy_(taps)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        K, H = self.taps.shape
        if frames.dim() != 5 or frames.shape[1] != H or tuple(frames.shape[2:]) != tuple(self.modes.shape[1:]):
            raise ValueError(f"frames must be [B, {H}, {', '.join(map(str, self.modes.shape[1:]))}], "
                             f"got {list(frames.shape)}")
        basis = self.modes.reshape(K, -1)  # [K, 2 n n]
        coeffs = frames.reshape(*frames.shape[:2], -1) @ basis.T  # [B, H, K]
        filtered = (coeffs * self.taps.T).sum(1)  # [B, K]
        return (filtered @ basis).reshape(frames.shape[0], *self.modes.shape[1:])
