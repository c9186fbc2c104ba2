"""Spatio-temporal linear predictor: each subaperture's slopes at t+lead from the last H frames of
the slopes of its (2r+1)×(2r+1) neighbourhood — one filter shared by every subaperture, i.e. a
single linear convolution layer over the 2H input channels, the linear analogue of a small
convolutional network (and of the "distributed" predictors of the AO literature).

Frozen flow moves a wavefront across subapertures at the wind's speed, so a subaperture's next
slopes are in its neighbours' past ones: a per-mode filter (``linear.py``) cannot use that, a
spatial neighbourhood can. With r = 1 and H = 20 the filter has 2·H·9 = 360 inputs per output
(720 weights): far fewer than the 4 360 of the modal filters, so it is well determined by a
quick campaign. Neighbours outside the pupil read zero, as the networks' inputs do.

Fitted by ridge least squares in float64 on the campaign (train split for the statistics, the
relative ridge parameter chosen on the validation split by the slope-space MSE, as the modal
predictor); predictions are computed per simulation (a gather and a per-simulation GEMM), so
a simulation alone equals itself in a batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from aocompanion.control.linear import DEFAULT_LAMBDAS, LinearPredictiveController, PredictorFile, _sample_batches
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, slopes_to_maps

FORMAT = "aocompanion.spatiotemporal_linear_predictor/1"


def neighbourhood_index(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """[n_valid, (2r+1)²] indices into the flattened, r-padded [n+2r, n+2r] grid of each valid
    subaperture's neighbours (row-major offsets), valid subapertures in the mask's row-major order."""
    mask = torch.as_tensor(mask, dtype=torch.bool).cpu()
    n = mask.shape[0]
    w = n + 2 * radius
    ys, xs = torch.nonzero(mask, as_tuple=True)
    d = torch.arange(-radius, radius + 1)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return ((ys[:, None] + radius + dy.reshape(1, -1)) * w + (xs[:, None] + radius + dx.reshape(1, -1))).contiguous()


def patches(maps: torch.Tensor, index: torch.Tensor, radius: int) -> torch.Tensor:
    """[B, C, n, n] maps -> [B, n_valid, C·(2r+1)²] neighbourhood features (zeros off the grid)."""
    B, C, n, _ = maps.shape
    padded = torch.nn.functional.pad(maps, (radius, radius, radius, radius)).reshape(B, C, -1)
    f = padded[:, :, index.to(maps.device)]  # [B, C, n_valid, P]
    return f.permute(0, 2, 1, 3).reshape(B, index.shape[0], -1)


class SpatioTemporalPredictor(PredictorFile):
    """ŝ(t+lead) at each valid subaperture = Wᵀ · features(neighbourhood history).

    weights : [2H·(2r+1)², 2] float32 (x and y outputs); mask : [n, n] valid subapertures.
    """

    def __init__(self, weights: torch.Tensor, mask: torch.Tensor, history: int = 20, lead: int = 2, radius: int = 1,
                 ridge: float = math.nan, fit_report: dict | None = None) -> None:
        if not (isinstance(radius, int) and radius >= 0):
            raise ValueError(f"radius = {radius!r} must be an integer >= 0")
        n_in = 2 * history * (2 * radius + 1) ** 2
        if tuple(weights.shape) != (n_in, 2):
            raise ValueError(f"weights must be [{n_in}, 2] for history {history}, radius {radius}, "
                             f"got {tuple(weights.shape)}")
        self.weights = weights.detach().to(torch.float32).cpu().contiguous()
        self.mask = torch.as_tensor(mask, dtype=torch.bool).cpu()
        self.history, self.lead, self.radius = int(history), int(lead), int(radius)
        self.ridge, self.fit_report = float(ridge), dict(fit_report or {})
        self.index = neighbourhood_index(self.mask, radius)

    @property
    def n_slopes(self) -> int:
        return 2 * int(self.mask.sum())

    def predict(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL slopes (arcsec, oldest first) -> [B, n_slopes] ŝ(t+lead)."""
        B = history.shape[0]
        maps = slopes_to_maps(history, self.mask.to(history.device))  # [B, H, 2, n, n]
        f = patches(maps.reshape(B, -1, *maps.shape[-2:]), self.index, self.radius)  # [B, n_valid, F]
        out = matmul_right(f, self.weights.to(history.device))  # [B, n_valid, 2]
        return torch.cat([out[..., 0], out[..., 1]], dim=-1)

    FORMAT, WHAT, KIND, FILE = FORMAT, "spatio-temporal linear predictor", "spatiotemporal", "spatiotemporal.pt"

    def state(self) -> dict:
        return {"weights": self.weights, "mask": self.mask, "history": self.history, "lead": self.lead,
                "radius": self.radius, "ridge": self.ridge, "fit_report": self.fit_report}

    @classmethod
    def from_state(cls, d: dict) -> "SpatioTemporalPredictor":
        return cls(d["weights"], d["mask"], int(d["history"]), int(d["lead"]), int(d["radius"]), float(d["ridge"]),
                   d["fit_report"])


def fit_spatiotemporal(train_samples, val_samples, context: ControlContext, *, radius: int = 1,
                       lambdas: Sequence[float] = DEFAULT_LAMBDAS, batch_size: int = 256) -> SpatioTemporalPredictor:
    """Ridge least squares of the shared neighbourhood filter on a campaign's train split, the
    relative ridge parameter chosen on the validation split (slope-space MSE)."""
    mask = context.valid_subapertures.cpu()
    index = neighbourhood_index(mask, radius)
    lead = int(getattr(train_samples, "lead", 2))
    gram = cross = None
    n = 0
    H = None
    for x, y in _sample_batches(train_samples, context, batch_size):
        H = int(x.shape[1])
        B = x.shape[0]
        f = patches(slopes_to_maps(x.double(), mask).reshape(B, -1, *mask.shape), index, radius).reshape(-1, 2 * H * index.shape[1])
        nv = index.shape[0]  # y [B, n_slopes]: the x block, then the y block
        tgt = torch.stack([y[:, :nv], y[:, nv:]], dim=-1).double().reshape(-1, 2)
        gram = f.T @ f if gram is None else gram + f.T @ f
        cross = f.T @ tgt if cross is None else cross + f.T @ tgt
        n += B
    if gram is None:
        raise ValueError("the training split holds no samples")
    val = list(_sample_batches(val_samples, context, batch_size))
    if not val:
        raise ValueError("the validation split holds no samples")
    scale = gram.diagonal().mean().clamp_min(1e-30)
    eye = torch.eye(gram.shape[0], dtype=gram.dtype)
    report = {"lambdas": [float(v) for v in lambdas], "val_l2": [], "n_train": n, "radius": radius}
    best = None
    for lam in lambdas:
        w = torch.linalg.solve(gram + (lam + 1e-12) * scale * eye, cross)
        p = SpatioTemporalPredictor(w.float(), mask, H, lead, radius, lam)
        err = sum(float((p.predict(xv) - yv).pow(2).sum()) for xv, yv in val) / sum(
            yv.numel() for _, yv in val)
        report["val_l2"].append(err)
        if best is None or err < best[0]:
            best = (err, lam, p)
    p = best[2]
    p.fit_report = {**report, "ridge": best[1]}
    return p


class SpatioTemporalController(LinearPredictiveController):
    """u(t) = M ŝ(t+2) with ŝ from a :class:`SpatioTemporalPredictor` over the last H POL frames
    (the pooled linear controller's history and step, with this predictor)."""

    def __init__(self, predictor: SpatioTemporalPredictor, name: str = "linear_spatiotemporal") -> None:
        super().__init__(predictor, name=name)

    def reset(self, context: ControlContext, batch: int) -> None:
        # no modal basis to check against M: the predictor works on slope maps of this mask
        if not torch.equal(context.valid_subapertures.cpu().bool(), self.predictor.mask):
            raise ValueError(f"controller {self.name!r}: the predictor was fitted on another set of valid subapertures")
        self.M = context.command_matrix.to(torch.float32)
        self.batch = int(batch)
        self.buffer = None
        self.predicted_slopes = None
