"""A parameterised linear controller with gradients: u(t) = M Σ_k a_k s_pol(t − k).

The smallest controller closed-loop training can act on: H taps ``a`` (a torch
parameter) on the history of POL slopes, through the command matrix M. ``a = (1, 0, …)`` is
the POL "integrator" of gain 1 (the command is the newest POL reconstruction); a POL
integrator of gain g is the infinite-tap filter a_k = g (1 − g)^k, which H taps truncate. It
serves the finite-difference gradient check of the differentiable loop
(``tests/sim/test_differentiable.py``) and as a baseline a fine-tune can start from.
"""

from __future__ import annotations

import torch
from torch import nn

from aocompanion.control.linear import LinearPredictor, modal_prediction
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Observation


class TappedPOLController(nn.Module):
    """u(t) = M Σ_{k<H} a_k s_pol(t − k); ``taps`` [H] (default: a POL integrator of gain
    ``gain`` truncated to H taps). Batched, differentiable in ``taps``; commands in nm."""

    latency = None

    def __init__(self, history: int = 4, gain: float = 0.5, taps: torch.Tensor | None = None,
                 name: str = "tapped-pol") -> None:
        super().__init__()
        if history < 1:
            raise ValueError(f"history = {history} must be >= 1")
        if taps is None:
            if not 0 < gain <= 1:
                raise ValueError(f"gain = {gain!r} is outside the accepted range (0, 1]")
            taps = gain * (1 - gain) ** torch.arange(history, dtype=torch.float64)
        taps = torch.as_tensor(taps, dtype=torch.float32)
        if taps.shape != (history,):
            raise ValueError(f"taps have shape {tuple(taps.shape)}, expected ({history},)")
        self.taps = nn.Parameter(taps.clone())
        self.history, self.name = int(history), name

    def reset(self, context: ControlContext, batch: int) -> None:
        self.M = context.command_matrix
        self.past: list[torch.Tensor] = []

    def step(self, obs: Observation) -> torch.Tensor:
        self.past = ([obs.pol_slopes] + self.past)[: self.history]
        s = sum(a * x for a, x in zip(self.taps.to(obs.pol_slopes.dtype), self.past))
        return matmul_right(s, self.M.T)


class TrainableLinearPredictor(nn.Module):
    """A fitted :class:`~aocompanion.control.linear.LinearPredictor` whose filter taps are a
    torch parameter, so closed-loop training can fine-tune it like a network.

    It computes exactly what the predictor computes (the same modal projection and reduction),
    and stands in for it wherever a ``LinearPredictor`` is used (``LinearPredictiveController``
    takes either). ``basis`` [n_slopes, K] is a fixed buffer; ``weights`` ([K, H] modal, or
    [H·K, K] full) the parameter. :meth:`to_predictor` gives a plain ``LinearPredictor`` back.
    """

    def __init__(self, predictor) -> None:
        super().__init__()
        self.register_buffer("basis", predictor.basis.detach().clone())
        self.weights = nn.Parameter(predictor.weights.detach().clone())
        self.history, self.lead, self.structure = predictor.history, predictor.lead, predictor.structure
        self.ridge, self.fit_report = predictor.ridge, dict(predictor.fit_report)

    @property
    def n_slopes(self) -> int:
        return int(self.basis.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.basis.shape[1])

    def predict_modes(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL history (arcsec, oldest first) -> [B, K] modal coefficients."""
        return modal_prediction(self, history)

    def predict(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL history (arcsec) -> [B, n_slopes] ŝ(t+lead), arcsec."""
        return matmul_right(self.predict_modes(history), self.basis.T)

    def to_predictor(self):
        """The plain (untrainable) ``LinearPredictor`` with the current taps."""
        return LinearPredictor(self.basis.cpu(), self.weights.detach().cpu(), history=self.history, lead=self.lead,
                               structure=self.structure, ridge=self.ridge,
                               fit_report={**self.fit_report, "closed_loop_fine_tuned": True})
