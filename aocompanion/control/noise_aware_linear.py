"""Noise-aware linear predictor: one modal LMMSE predictor per guide-star flux bin.

The optimal Wiener filter depends on the noise: at a bright star it follows the turbulence, at a
faint one it averages over more frames. A pooled predictor fitted on every magnitude of a campaign
is a compromise that trails persistence at the bright end (open-loop 94.4 vs 89.8 nm at
magnitudes 8–10 on the quick campaign). A real system knows its guide star's flux, so here each
magnitude bin of the campaign gets its own fit (the same phase-orthogonal modal basis, the same
ridge selection on the validation split restricted to the bin), and the controller picks, per
simulation, the bin of its guide star; magnitudes outside the edges take the nearest bin.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from torch.utils.data import Dataset

from aocompanion.control.linear import (
    DEFAULT_LAMBDAS,
    LinearPredictiveController,
    LinearPredictor,
    PredictorFile,
    fit_from_samples,
)
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext

DEFAULT_EDGES = (8.0, 10.0, 12.0, 14.0, 15.0, 16.0)
FORMAT = "aocompanion.noise_aware_linear_predictor/1"


class _Bin(Dataset):
    """The samples of a TrainingSamples-like dataset whose simulation's magnitude lies in [lo, hi)."""
    def __init__(self, samples, magnitude_of_sim, lo: float, hi: float, last: bool) -> None:
        self.samples = samples
        self.scale_arcsec, self.lead = samples.scale_arcsec, getattr(samples, "lead", 2)
        keep = []
        for i in range(len(samples)):
            m = float(magnitude_of_sim[samples.sample_index(i)[0]])
            if lo <= m < hi or (last and m == hi):
                keep.append(i)
        self.indices = keep

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int):
        return self.samples[self.indices[i]]


def _store_magnitudes(samples) -> torch.Tensor:
    import zarr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.as_tensor(zarr.open_group(str(samples.path), mode="r")["magnitude"][:], dtype=torch.float64)


class NoiseAwareLinearPredictor(PredictorFile):
    """Per-bin :class:`LinearPredictor` s on one basis; bins [edges[i], edges[i+1])."""
    def __init__(self, edges: Sequence[float], predictors: Sequence[LinearPredictor]) -> None:
        edges = [float(e) for e in edges]
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
            raise ValueError(f"edges = {edges} must be at least two increasing magnitudes")
        if len(predictors) != len(edges) - 1:
            raise ValueError(f"{len(edges) - 1} bins need as many predictors, got {len(predictors)}")
        first = predictors[0]
        for p in predictors:
            if p.structure != "modal" or p.history != first.history or p.lead != first.lead or \
                    not torch.equal(p.basis, first.basis) or p.fitted_for() != first.fitted_for():
                raise ValueError("the bins' predictors must be 'modal' and share history, lead, basis and "
                                 "command matrix")
        self.edges, self.predictors = edges, list(predictors)
        self.basis, self.history, self.lead = first.basis, first.history, first.lead
        self.weights = torch.stack([p.weights for p in predictors])  # [n_bins, K, H]

    @property
    def n_slopes(self) -> int:
        return int(self.basis.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.basis.shape[1])

    def bin_of(self, magnitude: torch.Tensor) -> torch.Tensor:
        """[B] magnitudes -> [B] bin indices (the nearest bin outside the edges)."""
        inner = torch.as_tensor(self.edges[1:-1], dtype=torch.float64)
        return torch.bucketize(torch.as_tensor(magnitude, dtype=torch.float64).cpu(), inner, right=True)

    # ---------------------------------------------------------------- persistence
    FORMAT, WHAT, KIND, FILE = FORMAT, "noise-aware linear predictor", "noise_aware", "noise_aware.pt"
    PLAIN_FILE = "noise_aware_plain.pt"

    def fitted_for(self) -> str:
        return self.predictors[0].fitted_for()

    def state(self) -> dict:
        return {"edges": list(self.edges), "predictors": [p.state_dict() for p in self.predictors]}

    @classmethod
    def from_state(cls, d: dict) -> "NoiseAwareLinearPredictor":
        return cls(d["edges"], [LinearPredictor.from_state(q) for q in d["predictors"]])


def fit_noise_aware(train_samples, val_samples, context: ControlContext, *, phase: torch.Tensor | None = None,
                    edges: Sequence[float] = DEFAULT_EDGES, lambdas: Sequence[float] = DEFAULT_LAMBDAS,
                    batch_size: int = 512) -> NoiseAwareLinearPredictor:
    """One ``fit_from_samples`` per magnitude bin of the campaign (train and val splits
    restricted to the bin's simulations); ValueError naming a bin without samples."""
    mags = _store_magnitudes(train_samples)
    preds = []
    for i, (lo, hi) in enumerate(zip(edges, edges[1:])):
        last = i == len(edges) - 2
        tr, va = (_Bin(s, mags, lo, hi, last) for s in (train_samples, val_samples))
        if not len(tr) or not len(va):
            raise ValueError(f"magnitude bin [{lo:g}, {hi:g}) has {len(tr)} training and {len(va)} validation "
                             f"samples: choose wider edges for this campaign")
        preds.append(fit_from_samples(tr, va, context, phase=phase, lambdas=lambdas, batch_size=batch_size))
    return NoiseAwareLinearPredictor(edges, preds)


class NoiseAwareController(LinearPredictiveController):
    """u(t) = M ŝ(t+2), each simulation predicted by the filters of its guide star's bin.

    magnitude : [B] the simulations' guide-star R magnitudes (the flux a real system knows).
    """

    def __init__(self, predictor: NoiseAwareLinearPredictor, magnitude: torch.Tensor,
                 name: str = "linear_noise_aware") -> None:
        super().__init__(predictor.predictors[0], name=name)
        self.noise_aware = predictor
        self.bins = predictor.bin_of(magnitude)

    def reset(self, context: ControlContext, batch: int) -> None:
        if len(self.bins) != batch:
            raise ValueError(f"controller {self.name!r} was built for {len(self.bins)} simulations, the run has {batch}")
        super().reset(context, batch)
        self.basis = self.noise_aware.basis.to(context.device)
        self.w = self.noise_aware.weights.to(context.device)[self.bins.to(context.device)]  # [B, K, H]

    def predict(self, history: torch.Tensor) -> torch.Tensor:
        """Each simulation's history through its own bin's filters (elementwise over the batch:
        no cross-simulation GEMM)."""
        a = matmul_right(history.to(self.basis.dtype), self.basis)  # [B, H, K]
        return matmul_right((a * self.w.transpose(1, 2)).sum(1), self.basis.T)
