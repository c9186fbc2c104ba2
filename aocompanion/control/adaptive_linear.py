"""Adaptive linear predictor: per-mode Wiener filters refitted on the run's own POL telemetry
while the loop runs, by recursive least squares (RLS) with exponential forgetting — the kind
of predictive control deployed on Keck and SCExAO, where the filters follow the night's winds
instead of a training campaign's.

Each simulation of the batch and each mode k of the :class:`~aocompanion.control.linear.
LinearPredictor`'s basis has its own H-tap filter w_k, started at the batch-fitted predictor's
taps. Every frame t the pair (x, y) = (a_k(t-lead-H+1 … t-lead), a_k(t)) of POL modal
coefficients, which the loop has just measured, updates it:

    g = P x / (λ + xᵀ P x),   w += g (y − wᵀ x),   P = (P − g xᵀ P) / λ.

The target is the measured POL coefficient, not the (unknown) best-fit one: its noise is
independent of the regressors' past, so the least-squares filter is the same. λ sets the memory
(1 / (1 − λ) frames, 500 at the default 0.998); ``prior_frames`` weighs the batch fit as that
many frames of data (P starts at I / (prior_frames · var_k), var_k each mode's POL variance
over the first H + lead frames), so the filter starts as the batch fit and moves off it as the
run's own statistics accumulate. With λ = 1 and a vanishing prior the filter after N frames is
the ordinary least-squares fit of those N pairs (``tests/control/test_adaptive_linear.py``).

Batch invariance: every operation is elementwise or a reduction over a per-simulation axis
(no GEMM across simulations), so a simulation alone equals itself inside a batch.
Cost at batch 1 (K = 218, H = 20): about K·H² = 87 000 multiply-adds a frame for P, measured
in ``aoc bench``-style timing.
"""

from __future__ import annotations

import torch

from aocompanion.control.linear import LinearPredictiveController, LinearPredictor
from aocompanion.models.history import push_history
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Observation

# photons per subaperture and frame below which the closed-loop refit is not trusted (class doc)
MIN_PHOTONS_TO_ADAPT = 1.0
TRUST = ("validated", "always")


def adapt_from_photons(photons_per_subap: torch.Tensor, minimum: float = MIN_PHOTONS_TO_ADAPT) -> torch.Tensor:
    """[B] bool: refit where the guide star gives at least ``minimum`` photons per subaperture
    and frame (magnitude <= ~16.4 on the Gemini preset)."""
    return torch.as_tensor(photons_per_subap) >= minimum


class AdaptiveLinearController(LinearPredictiveController):
    """u(t) = M ŝ(t+lead), ŝ from per-simulation modal filters refitted by RLS every frame.

    predictor : the batch-fitted ``"modal"`` :class:`LinearPredictor` the filters start from.
    forgetting : λ in (0, 1]; memory 1 / (1 − λ) frames.
    prior_frames : weight of the starting filters, in frames of data (> 0).
    learn_after : frames after ``reset`` before updates start (>= history + lead).
    adapt : [B] bool, which simulations refit their filters (None: all); the others keep the
        batch fit. Why: where the WFS is photon-starved the measured slopes shrink with the
        spot's flux and their bias depends on the command on the mirror, so the POL telemetry
        is no longer open-loop data and a refit in closed loop chases its own effect (at
        magnitude 18, 0.2 photons per subaperture and frame, 9 of 10 simulations diverged).
        ``adapt_from_photons`` builds it from the guide star's flux.
    trust : which filter predicts, per simulation and mode. ``"validated"`` (default): the
        refitted one only where its a-priori error on the run's own telemetry — each new POL
        coefficient against the prediction made before it arrived, exponentially averaged with
        the forgetting factor — is below the batch fit's on the same pairs; else the batch fit.
        Both errors carry the same measurement noise of the target (independent of the past),
        so their difference is the difference of the filters' prediction errors: the refit is
        used where it has shown it predicts better, not merely where the star is bright. Why:
        with ``"always"`` the refit lost to the batch fit from magnitude 12 on (quick preset,
        10 simulations: 86.3 vs 86.4 % at 12, 66.3 vs 72.5 % at 16), where the noise in the
        regressors biases a short-memory least-squares fit. ``"always"``: the refit everywhere
        it adapts.
    """

    def __init__(self, predictor: LinearPredictor, forgetting: float = 0.998, prior_frames: float = 200.0,
                 learn_after: int | None = None, name: str = "adaptive-lmmse",
                 adapt: torch.Tensor | None = None, trust: str = "validated") -> None:
        if predictor.structure != "modal":
            raise ValueError(f"the adaptive predictor refits per-mode filters: predictor.structure must be "
                             f"'modal', got {predictor.structure!r}")
        if not 0 < forgetting <= 1:
            raise ValueError(f"forgetting = {forgetting!r} is outside the accepted range (0, 1]")
        if not prior_frames > 0:
            raise ValueError(f"prior_frames = {prior_frames!r} must be > 0")
        span = predictor.history + predictor.lead
        if learn_after is not None and learn_after < span:
            raise ValueError(f"learn_after = {learn_after} must be >= history + lead = {span}")
        if trust not in TRUST:
            raise ValueError(f"trust = {trust!r} is not one of {', '.join(TRUST)}")
        super().__init__(predictor, name=name)
        self.trust = trust
        self.w0 = predictor.weights  # [K, H], the batch fit (moved to the run's device by reset)
        self.err_refit: torch.Tensor | None = None  # [B, K] averaged a-priori squared errors
        self.err_batch: torch.Tensor | None = None
        self.forgetting, self.prior_frames = float(forgetting), float(prior_frames)
        self.learn_after = span if learn_after is None else int(learn_after)
        self.adapt = None if adapt is None else torch.as_tensor(adapt, dtype=torch.bool)

    def reset(self, context: ControlContext, batch: int) -> None:
        super().reset(context, batch)
        p = self.predictor
        self.basis = p.basis.to(context.device)
        self.w0 = p.weights.to(context.device)  # [K, H], the batch fit
        self.w = self.w0.unsqueeze(0).expand(batch, -1, -1).clone()  # [B, K, H]
        self.err_refit: torch.Tensor | None = None  # [B, K] averaged a-priori squared errors
        self.err_batch: torch.Tensor | None = None
        self.P: torch.Tensor | None = None  # [B, K, H, H], set at the first update
        self.modal: torch.Tensor | None = None  # [B, H + lead, K] POL modal coefficients
        self.frames = 0
        if self.adapt is not None and len(self.adapt) != batch:
            raise ValueError(f"controller {self.name!r}: adapt has {len(self.adapt)} entries, the run {batch} simulations")
        self._adapt = None if self.adapt is None else self.adapt.to(context.device)[:, None, None]

    # -- the filter, on modal coefficients ------------------------------------------------
    def start(self, modal_history: torch.Tensor) -> None:
        """P = I / (prior_frames · var_k) from a [B, T, K] record of modal coefficients."""
        B, _, K = modal_history.shape
        H = self.predictor.history
        var = modal_history.pow(2).mean(1).clamp_min(1e-30)  # [B, K]
        eye = torch.eye(H, dtype=modal_history.dtype, device=modal_history.device)
        self.P = eye.expand(B, K, H, H) / (self.prior_frames * var)[..., None, None]

    def update(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """One RLS step per simulation and mode: x [B, K, H] regressors (oldest first), y [B, K]."""
        lam = self.forgetting
        Px = (self.P * x.unsqueeze(-2)).sum(-1)  # [B, K, H]
        denom = lam + (x * Px).sum(-1)  # [B, K]
        g = Px / denom.unsqueeze(-1)
        err = y - (self.w * x).sum(-1)
        # a-priori errors of the refit and of the batch fit on this pair (``trust``)
        e_batch = y - (self.w0 * x).sum(-1)
        if self.err_refit is None:
            self.err_refit, self.err_batch = torch.zeros_like(err), torch.zeros_like(err)
        self.err_refit = lam * self.err_refit + err.square()
        self.err_batch = lam * self.err_batch + e_batch.square()
        self.w = self.w + g * err.unsqueeze(-1)
        # P - g (Px)ᵀ: P is symmetric, so xᵀ P = (P x)ᵀ; symmetrised against drift
        P = (self.P - g.unsqueeze(-1) * Px.unsqueeze(-2)) / lam
        self.P = 0.5 * (P + P.transpose(-1, -2))

    def filters(self) -> torch.Tensor:
        """[B, K, H]: the taps that predict (``trust``): the refit where it has validated."""
        if self.trust == "always" or self.err_refit is None:
            return self.w
        use = (self.err_refit < self.err_batch).unsqueeze(-1)
        return torch.where(use, self.w, self.w0.expand_as(self.w))

    def step(self, obs: Observation) -> torch.Tensor:
        s = obs.pol_slopes
        if s is None:
            raise ValueError(f"controller {self.name!r} needs POL slopes (latency must not be 0)")
        p = self.predictor
        a = matmul_right(s.to(self.basis.dtype), self.basis)  # [B, K]
        span = p.history + p.lead
        self.modal = push_history(self.modal, a, span)
        self.frames += 1
        if self.frames >= self.learn_after:
            if self.P is None:
                self.start(self.modal)
            w_before = self.w
            self.update(self.modal[:, :p.history].transpose(1, 2), a)
            if self._adapt is not None:  # the simulations that do not adapt keep the batch fit
                self.w = torch.where(self._adapt, self.w, w_before)
        hist = self.modal[:, -p.history:].transpose(1, 2)  # [B, K, H], the newest H frames
        a_hat = (self.filters() * hist).sum(-1)
        self.predicted_slopes = matmul_right(a_hat, self.basis.T)
        return matmul_right(self.predicted_slopes, self.M.T)
