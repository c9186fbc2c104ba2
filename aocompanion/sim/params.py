"""Per-simulation parameters of a batch: each simulation has its own seed, seeing, winds
and guide-star magnitude."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from aocompanion.sim.config import SystemConfig

# Physical ranges (accepted, both ends included). r0 at its reference wavelength (500 nm):
# below a centimetre or above a metre no site has it, and the pupil sampling (cm-scale pixels)
# could not represent it; L0 beyond 10 km is indistinguishable from Kolmogorov over an 8 m
# pupil, and the screens' lowest frequencies overflow float32 long before 1e12 m (a NaN Strehl).
R0_RANGE_M = (0.01, 1.0)
L0_RANGE_M = (1.0, 1.0e4)
WIND_SPEED_MAX_MPS = 1000.0  # beyond any atmosphere; the per-frame bound is AOSystem's


def _as(t, dtype) -> torch.Tensor:
    return torch.as_tensor(t, dtype=dtype).cpu()


def _override(kw: dict[str, torch.Tensor], overrides: dict) -> dict[str, torch.Tensor]:
    """``kw`` with ``overrides`` broadcast to each field's shape and dtype."""
    kw = dict(kw)
    for k, v in overrides.items():
        if k not in kw:
            raise ValueError(f"unknown SimParams field {k!r}; fields: {', '.join(kw)}")
        v = torch.as_tensor(v, dtype=kw[k].dtype)
        kw[k] = v.expand_as(kw[k]).clone() if v.ndim < kw[k].ndim or v.shape != kw[k].shape else v
    return kw


@dataclass(frozen=True)
class SimParams:
    """Batch parameters, B simulations × L layers.

    r0_m [B] (at the atmosphere's r0 wavelength), L0_m [B], wind_speed_mps [B, L],
    wind_dir_deg [B, L], magnitude [B] (R band), seed [B] int64.
    """

    r0_m: torch.Tensor
    L0_m: torch.Tensor
    wind_speed_mps: torch.Tensor
    wind_dir_deg: torch.Tensor
    magnitude: torch.Tensor
    seed: torch.Tensor

    def __post_init__(self) -> None:
        for f, dt in (("r0_m", torch.float64), ("L0_m", torch.float64), ("wind_speed_mps", torch.float64),
                      ("wind_dir_deg", torch.float64), ("magnitude", torch.float64), ("seed", torch.int64)):
            object.__setattr__(self, f, _as(getattr(self, f), dt))
        B = self.r0_m.shape[0] if self.r0_m.ndim == 1 else -1
        if B < 1:
            raise ValueError(f"r0_m must be a 1-D tensor of at least one simulation, got shape {tuple(self.r0_m.shape)}")
        for f in ("L0_m", "magnitude", "seed"):
            if tuple(getattr(self, f).shape) != (B,):
                raise ValueError(f"{f} has shape {tuple(getattr(self, f).shape)}, expected ({B},)")
        for f in ("wind_speed_mps", "wind_dir_deg"):
            t = getattr(self, f)
            if t.ndim != 2 or t.shape[0] != B or t.shape != self.wind_speed_mps.shape:
                raise ValueError(f"{f} has shape {tuple(t.shape)}, expected ({B}, n_layers)")
        for f, (lo, hi) in (("r0_m", R0_RANGE_M), ("L0_m", L0_RANGE_M)):
            t = getattr(self, f)
            if not bool(((t >= lo) & (t <= hi)).all()):  # NaN fails both comparisons
                raise ValueError(f"{f} must be in [{lo:g}, {hi:g}] m (accepted range), got {t.tolist()}")
        if not bool(torch.isfinite(self.magnitude).all()) or bool((self.magnitude.abs() > 30).any()):
            raise ValueError(f"magnitude must be finite, in [-30, 30], got {self.magnitude.tolist()}")
        v = self.wind_speed_mps
        if not bool(((v >= 0) & (v <= WIND_SPEED_MAX_MPS)).all()):
            raise ValueError(f"wind_speed_mps must be in [0, {WIND_SPEED_MAX_MPS:g}] m/s (accepted range), "
                             f"got {v.tolist()}")
        if not bool(torch.isfinite(self.wind_dir_deg).all()):
            raise ValueError("wind_dir_deg must be finite")

    @property
    def batch(self) -> int:
        return int(self.r0_m.shape[0])

    @property
    def n_layers(self) -> int:
        return int(self.wind_speed_mps.shape[1])

    @classmethod
    def from_config(cls, cfg: SystemConfig, batch: int = 1, seed: int = 0, **overrides) -> "SimParams":
        """B copies of the configuration's values with seeds seed, seed+1, ...; keyword
        overrides (scalars or per-simulation values) replace fields."""
        if batch < 1:
            raise ValueError(f"batch = {batch} must be >= 1")
        a = cfg.atmosphere
        L = a.n_layers
        kw = dict(
            r0_m=torch.full((batch,), a.r0_m, dtype=torch.float64),
            L0_m=torch.full((batch,), a.L0_m, dtype=torch.float64),
            wind_speed_mps=torch.tensor(a.wind_speed_mps, dtype=torch.float64).expand(batch, L).clone(),
            wind_dir_deg=torch.tensor(a.wind_dir_deg, dtype=torch.float64).expand(batch, L).clone(),
            magnitude=torch.full((batch,), cfg.guide_star.magnitude, dtype=torch.float64),
            seed=torch.arange(seed, seed + batch, dtype=torch.int64),
        )
        return cls(**_override(kw, overrides))

    def replace(self, **overrides) -> "SimParams":
        """A copy with fields replaced by scalars or per-simulation values (broadcast)."""
        return SimParams(**_override({f.name: getattr(self, f.name) for f in fields(self)}, overrides))

    def select(self, index) -> "SimParams":
        """The simulations at ``index`` (int, slice, list or tensor)."""
        idx = torch.as_tensor(index) if not isinstance(index, slice) else index
        kw = {}
        for f in fields(self):
            t = getattr(self, f.name)
            v = t[idx]
            kw[f.name] = v.unsqueeze(0) if v.ndim < t.ndim else v
        return SimParams(**kw)

    @staticmethod
    def concat(parts: list["SimParams"]) -> "SimParams":
        return SimParams(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(SimParams)})
