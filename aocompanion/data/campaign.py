"""Training campaigns: what is simulated (design §1 distributions, §3 windows) and how it is drawn.

A campaign is ``n_sims`` independent closed-loop simulations under the POL integrator. Each
simulation's parameters (r0, per-layer wind speeds and directions, guide-star magnitude, the
simulator's noise seed) are drawn from :class:`ParameterDistributions`.

Reproducibility: simulation ``i`` of a campaign with seed ``S`` draws its parameters from its
own generator, ``numpy.random.Generator(PCG64(SeedSequence([S, i])))``, always in the same order
(r0, speeds, directions, magnitude, simulator seed). So its parameters — and, since the simulator
depends only on a simulation's own parameters and seed, its data — are the same whatever the
number of workers, the chunking, or the order in which chunks run.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aocompanion.sim.config import _check_int
from aocompanion.sim.params import SimParams

# Version of the way parameters are drawn; stored with every campaign so that a change of the
# drawing order or method can never silently resume an old store with new parameters.
DRAW_VERSION = 1

# Redrawing negative normal draws is a rejection loop; with the design's means and stds the
# rejection probability is at most Phi(-2) ≈ 2.3 %, so this bound is never hit in practice —
# it only guards against a pathological distribution (mean far below zero) looping forever.
_MAX_REDRAWS = 10_000


def _check_pos(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r} must be a finite number > 0")


def _check_finite(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value)):
        raise ValueError(f"{name} = {value!r} must be a finite number")



@dataclass(frozen=True)
class ParameterDistributions:
    """Distributions of the per-simulation parameters (design §1, Table 1).

    r0 ~ N(r0_mean_m, r0_std_m) in metres at 500 nm, negative (and zero) draws redrawn;
    wind speed of layer k ~ N(wind_speed_mean_mps[k], wind_speed_std_mps[k]) in m/s, negative
    draws redrawn; wind direction of each layer ~ U[wind_dir_low_deg, wind_dir_high_deg) in
    degrees; guide-star magnitude ~ U(magnitude_low, magnitude_high) (R band); outer scale fixed
    at L0_m metres.
    """

    r0_mean_m: float = 0.15
    r0_std_m: float = 0.02
    L0_m: float = 30.0
    wind_speed_mean_mps: tuple[float, ...] = (5.0, 10.0, 25.0)
    wind_speed_std_mps: tuple[float, ...] = (2.5, 5.0, 10.0)
    wind_dir_low_deg: float = 0.0
    wind_dir_high_deg: float = 360.0
    magnitude_low: float = 8.0
    magnitude_high: float = 16.0

    def __post_init__(self) -> None:
        _check_pos("r0_mean_m", self.r0_mean_m)
        _check_pos("r0_std_m", self.r0_std_m)
        _check_pos("L0_m", self.L0_m)
        if len(self.wind_speed_mean_mps) < 1:
            raise ValueError("wind_speed_mean_mps must hold at least one layer")
        if len(self.wind_speed_std_mps) != len(self.wind_speed_mean_mps):
            raise ValueError(f"wind_speed_std_mps has {len(self.wind_speed_std_mps)} entries, expected "
                             f"{len(self.wind_speed_mean_mps)} (one per layer, like wind_speed_mean_mps)")
        for k, (m, s) in enumerate(zip(self.wind_speed_mean_mps, self.wind_speed_std_mps)):
            _check_finite(f"wind_speed_mean_mps[{k}]", m)
            if m < 0:
                raise ValueError(f"wind_speed_mean_mps[{k}] = {m!r} must be >= 0")
            _check_pos(f"wind_speed_std_mps[{k}]", s)
        _check_finite("wind_dir_low_deg", self.wind_dir_low_deg)
        _check_finite("wind_dir_high_deg", self.wind_dir_high_deg)
        if not self.wind_dir_low_deg < self.wind_dir_high_deg:
            raise ValueError(f"wind_dir_low_deg = {self.wind_dir_low_deg!r} must be < "
                             f"wind_dir_high_deg = {self.wind_dir_high_deg!r}")
        _check_finite("magnitude_low", self.magnitude_low)
        _check_finite("magnitude_high", self.magnitude_high)
        if not self.magnitude_low < self.magnitude_high:
            raise ValueError(f"magnitude_low = {self.magnitude_low!r} must be < "
                             f"magnitude_high = {self.magnitude_high!r}")

    @property
    def n_layers(self) -> int:
        return len(self.wind_speed_mean_mps)


@dataclass(frozen=True)
class DrawnParameters:
    """Parameters of a set of simulations, as numpy arrays along ``sim``.

    index : [B] int64 simulation index within the campaign.
    r0_m : [B] float64, m at 500 nm.  L0_m : [B] float64, m.
    wind_speed_mps : [B, n_layers] float64, m/s.  wind_dir_deg : [B, n_layers] float64, degrees.
    magnitude : [B] float64, R-band magnitude.  seed : [B] int64, the simulator's noise seed.
    """

    index: np.ndarray
    r0_m: np.ndarray
    L0_m: np.ndarray
    wind_speed_mps: np.ndarray
    wind_dir_deg: np.ndarray
    magnitude: np.ndarray
    seed: np.ndarray

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def to_sim_params(self):
        """The simulator's batched ``SimParams`` (float64 tensors as drawn, int64 seeds)."""
        import torch


        f = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        return SimParams(r0_m=f(self.r0_m), L0_m=f(self.L0_m), wind_speed_mps=f(self.wind_speed_mps),
                         wind_dir_deg=f(self.wind_dir_deg), magnitude=f(self.magnitude),
                         seed=torch.as_tensor(self.seed, dtype=torch.int64))


def _positive_normal(rng: np.random.Generator, mean: float, std: float, name: str) -> float:
    """One draw of N(mean, std) conditioned on > 0 (negative or zero draws redrawn, design §1)."""
    for _ in range(_MAX_REDRAWS):
        x = rng.normal(mean, std)
        if x > 0:
            return float(x)
    raise RuntimeError(f"{name}: {_MAX_REDRAWS} draws of N({mean}, {std}) were all <= 0")


def draw_one(dist: ParameterDistributions, campaign_seed: int, index: int) -> dict[str, Any]:
    """Parameters of simulation ``index`` of the campaign seeded ``campaign_seed``.

    Depends on nothing but these three arguments (see the module docstring). The order of
    draws is part of :data:`DRAW_VERSION`: change it and bump the version.
    """
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([campaign_seed, index])))
    r0 = _positive_normal(rng, dist.r0_mean_m, dist.r0_std_m, "r0_m")
    speeds = [_positive_normal(rng, m, s, f"wind_speed_mps[{k}]")
              for k, (m, s) in enumerate(zip(dist.wind_speed_mean_mps, dist.wind_speed_std_mps))]
    dirs = rng.uniform(dist.wind_dir_low_deg, dist.wind_dir_high_deg, size=dist.n_layers)
    mag = float(rng.uniform(dist.magnitude_low, dist.magnitude_high))
    # The simulator's noise seed: 63 bits so it fits a signed int64 tensor.
    seed = int(rng.integers(0, 2**63 - 1, dtype=np.int64))
    return {"r0_m": r0, "L0_m": float(dist.L0_m), "wind_speed_mps": speeds,
            "wind_dir_deg": [float(d) for d in dirs], "magnitude": mag, "seed": seed}


def draw_parameters(dist: ParameterDistributions, campaign_seed: int,
                    indices: np.ndarray | range | list[int]) -> DrawnParameters:
    """Parameters of the simulations ``indices`` (any subset, any order) of a campaign."""
    idx = np.asarray(list(indices), dtype=np.int64)
    rows = [draw_one(dist, campaign_seed, int(i)) for i in idx]
    n_layers = dist.n_layers

    def col(key: str, dtype=np.float64) -> np.ndarray:
        return np.asarray([r[key] for r in rows], dtype=dtype)

    return DrawnParameters(
        index=idx,
        r0_m=col("r0_m"),
        L0_m=col("L0_m"),
        wind_speed_mps=col("wind_speed_mps").reshape(len(idx), n_layers),
        wind_dir_deg=col("wind_dir_deg").reshape(len(idx), n_layers),
        magnitude=col("magnitude"),
        seed=col("seed", np.int64),
    )


@dataclass(frozen=True)
class Campaign:
    """One training campaign: how many simulations, how they run, what is kept (design §3).

    Each simulation runs ``steps`` frames under the POL integrator with ``gain``; after
    ``burn_in`` frames the remaining ``steps - burn_in`` frames are cut into ``n_windows`` equal
    segments and the first ``window_frames`` consecutive frames of each segment are kept (so the
    windows are evenly spaced: with the defaults they start at frames 100, 180, 260, 340, 420).

    ``sims_per_chunk`` simulations form one chunk: the unit of work, of storage along ``sim``
    and of resumption, and the batch handed to the simulator. It is part of the campaign
    because the batch a simulation ran in is part of how its floating-point results arose.

    A window is *in lock* when its mean residual RMS is below ``lock_ratio`` times its mean
    open-loop RMS (see :func:`aocompanion.data.generate.in_lock`).
    """

    n_sims: int
    seed: int = 0
    sims_per_chunk: int = 8
    steps: int = 500
    burn_in: int = 100
    n_windows: int = 5
    window_frames: int = 50
    gain: float = 0.35
    lock_ratio: float = 0.5
    distributions: ParameterDistributions = field(default_factory=ParameterDistributions)
    draw_version: int = DRAW_VERSION

    def __post_init__(self) -> None:
        _check_int("n_sims", self.n_sims, 1)
        _check_int("seed", self.seed, 0, 2**63 - 1)
        _check_int("sims_per_chunk", self.sims_per_chunk, 1, 100_000)
        _check_int("steps", self.steps, 1)
        _check_int("burn_in", self.burn_in, 0, self.steps - 1)
        _check_int("n_windows", self.n_windows, 1)
        _check_int("window_frames", self.window_frames, 1)
        segment = (self.steps - self.burn_in) // self.n_windows
        if self.window_frames > segment:
            raise ValueError(
                f"window_frames = {self.window_frames} must be in [1, {segment}]: "
                f"{self.n_windows} windows must fit in the {self.steps - self.burn_in} frames after "
                f"the burn-in without overlapping")
        _check_pos("gain", self.gain)
        if not self.gain < 2:
            raise ValueError(f"gain = {self.gain!r} must be in (0, 2)")
        _check_pos("lock_ratio", self.lock_ratio)
        if self.draw_version != DRAW_VERSION:
            raise ValueError(f"draw_version = {self.draw_version!r}: this package draws parameters with "
                             f"version {DRAW_VERSION} only")

    # --- derived ------------------------------------------------------------------------
    @property
    def window_starts(self) -> np.ndarray:
        """[n_windows] int64: the first frame of each window."""
        segment = (self.steps - self.burn_in) // self.n_windows
        return self.burn_in + segment * np.arange(self.n_windows, dtype=np.int64)

    @property
    def window_frame_index(self) -> np.ndarray:
        """[n_windows, window_frames] int64: the simulation frame of each kept frame."""
        return self.window_starts[:, None] + np.arange(self.window_frames, dtype=np.int64)[None, :]

    @property
    def record_frames(self) -> list[int]:
        """Sorted frames the simulator must record (all windows' frames, flattened)."""
        return [int(t) for t in self.window_frame_index.reshape(-1)]

    @property
    def n_chunks(self) -> int:
        return -(-self.n_sims // self.sims_per_chunk)

    def chunk_slice(self, k: int) -> slice:
        """The simulations of chunk ``k``."""
        if not 0 <= k < self.n_chunks:
            raise IndexError(f"chunk {k} outside [0, {self.n_chunks})")
        return slice(k * self.sims_per_chunk, min((k + 1) * self.sims_per_chunk, self.n_sims))

    def chunk_of(self, sim: int) -> int:
        return sim // self.sims_per_chunk

    def draw(self, indices: np.ndarray | range | list[int] | None = None) -> DrawnParameters:
        """Parameters of the simulations ``indices`` (default: all)."""
        return draw_parameters(self.distributions, self.seed, range(self.n_sims) if indices is None else indices)

    def with_overrides(self, **kw: Any) -> "Campaign":
        return dataclasses.replace(self, **kw)

    # --- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Campaign":
        d = dict(d)
        dist = d.pop("distributions", {})
        dist = {k: tuple(v) if isinstance(v, list) else v for k, v in dist.items()}
        return cls(distributions=ParameterDistributions(**dist), **d)

    @classmethod
    def from_json(cls, s: str) -> "Campaign":
        return cls.from_dict(json.loads(s))
