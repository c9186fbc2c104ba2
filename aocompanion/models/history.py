"""The frame history a predictor sees: the last H frames, oldest first, padded at the start.

Shared by the dense CNN's and the linear predictor's controllers and by the ConvLSTM's
modal skip, so that all of them pad the first frames after a reset in the same way.
"""

from __future__ import annotations

import torch


def push_history(buffer: torch.Tensor | None, frame: torch.Tensor, length: int) -> torch.Tensor:
    """The last ``length`` frames [B, length, ...] (oldest first) after appending ``frame`` [B, ...].

    ``buffer`` is None for the first frame after a reset: every slot then starts as that frame,
    and shifting left keeps those copies in front, so until ``length`` frames exist the oldest
    real frame pads the history — a frozen stretch of real data rather than zeros, which a
    predictor never saw.
    """
    if buffer is None:
        return frame.unsqueeze(1).expand(-1, length, *frame.shape[1:]).clone()
    return torch.cat([buffer[:, 1:], frame.unsqueeze(1)], dim=1)
