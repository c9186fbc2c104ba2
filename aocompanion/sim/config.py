"""Frozen, validated configuration of the simulated AO system (design §1).

Every dataclass checks its fields on construction and raises ``ValueError`` naming the
parameter and the accepted range. ``preset("gemini")`` is the paper's Table 1 with the
decisions of docs/design.md; ``SystemConfig.with_overrides({"atmosphere.r0_m": 0.1})`` changes fields by
dotted name so notebooks can build configs from a preset plus plain parameters.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any


def _check(name: str, value: float, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise ValueError unless ``lo (<|<=) value (<|<=) hi`` and value is finite."""
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    rng = f"{'(' if lo_open or lo is None else '['}{lo_s}, {hi_s}{')' if hi_open or hi is None else ']'}"
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        raise ValueError(f"{name} = {value!r} is outside the accepted range {rng}")


def _check_int(name: str, value: int, lo: int, hi: int | None = None) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo or (hi is not None and value > hi):
        raise ValueError(f"{name} = {value!r} must be an integer in [{lo}, {'inf' if hi is None else hi}]")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} = {value!r} is not one of {', '.join(choices)}")


@dataclass(frozen=True)
class TelescopeConfig:
    """Telescope pupil. Spider angles are measured from the vertical (+y) axis, in degrees."""

    diameter_m: float = 8.0
    obstruction_ratio: float = 0.165
    spider_width_m: float = 0.012
    spider_angles_deg: tuple[float, ...] = (43.0, -43.0, 137.0, -137.0)
    pupil_supersampling: int = 8  # sub-pixel samples per axis for the grey (anti-aliased) pupil

    def __post_init__(self) -> None:
        _check("telescope.diameter_m", self.diameter_m, 0, None, lo_open=True)
        _check("telescope.obstruction_ratio", self.obstruction_ratio, 0, 1, hi_open=True)
        _check("telescope.spider_width_m", self.spider_width_m, 0, self.diameter_m / 4)
        for a in self.spider_angles_deg:
            _check("telescope.spider_angles_deg[i]", a, -360, 360)
        _check_int("telescope.pupil_supersampling", self.pupil_supersampling, 1, 64)


@dataclass(frozen=True)
class AtmosphereConfig:
    """Frozen-flow von Kármán layers; r0 is the integrated Fried parameter at ``r0_wavelength_m``.

    The defaults are the Table-1 means (design §1): a single run uses them unless told otherwise.
    """

    r0_m: float = 0.15
    r0_wavelength_m: float = 500e-9
    L0_m: float = 30.0
    altitudes_m: tuple[float, ...] = (0.0, 4000.0, 10000.0)
    cn2_fractions: tuple[float, ...] = (0.70, 0.25, 0.05)
    wind_speed_mps: tuple[float, ...] = (5.0, 10.0, 25.0)
    wind_dir_deg: tuple[float, ...] = (0.0, 90.0, 200.0)
    screen_margin_px: int = 4  # extra screen pixels around the pupil, on each side

    def __post_init__(self) -> None:
        _check("atmosphere.r0_m", self.r0_m, 0, 10, lo_open=True)
        _check("atmosphere.r0_wavelength_m", self.r0_wavelength_m, 0, 1e-4, lo_open=True)
        _check("atmosphere.L0_m", self.L0_m, 0, 1e5, lo_open=True)
        n = len(self.cn2_fractions)
        if n < 1:
            raise ValueError("atmosphere.cn2_fractions must hold at least one layer")
        for name in ("altitudes_m", "wind_speed_mps", "wind_dir_deg"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"atmosphere.{name} has {len(getattr(self, name))} entries, "
                                 f"expected {n} (one per layer, like cn2_fractions)")
        for f in self.cn2_fractions:
            _check("atmosphere.cn2_fractions[i]", f, 0, 1, lo_open=True)
        if abs(sum(self.cn2_fractions) - 1) > 1e-6:
            raise ValueError(f"atmosphere.cn2_fractions sum to {sum(self.cn2_fractions):g}, must sum to 1")
        for v in self.wind_speed_mps:
            _check("atmosphere.wind_speed_mps[i]", v, 0, 1000)
        for a in self.altitudes_m:
            _check("atmosphere.altitudes_m[i]", a, 0, 1e5)
        for d in self.wind_dir_deg:
            _check("atmosphere.wind_dir_deg[i]", d, -360, 720)
        _check_int("atmosphere.screen_margin_px", self.screen_margin_px, 2, 256)

    @property
    def n_layers(self) -> int:
        return len(self.cn2_fractions)


@dataclass(frozen=True)
class WFSConfig:
    """Shack–Hartmann sensor. Detector pixels are Nyquist (lambda/2d) at ``wavelength_m``."""

    n_subapertures: int = 16
    wavelength_m: float = 640e-9
    detector_pixels: int = 8  # per subaperture and axis; field = detector_pixels * lambda/(2d)
    pixel_subsampling: int = 2  # field samples per detector pixel and axis, summed: pixel integration
    valid_fraction: float = 0.5  # minimum illuminated fraction of a valid subaperture
    cog_threshold: float = 0.01  # fraction of each subaperture's peak subtracted before CoG
    read_noise_e: float = 0.0
    photon_noise: str = "poisson"  # poisson | gaussian (differentiable) | none
    mode: str = "diffractive"  # diffractive | geometric

    def __post_init__(self) -> None:
        _check_int("wfs.n_subapertures", self.n_subapertures, 2, 256)
        _check("wfs.wavelength_m", self.wavelength_m, 1e-7, 1e-5)
        _check_int("wfs.detector_pixels", self.detector_pixels, 2, 64)
        _check_int("wfs.pixel_subsampling", self.pixel_subsampling, 1, 8)
        _check("wfs.valid_fraction", self.valid_fraction, 0, 1, lo_open=True)
        _check("wfs.cog_threshold", self.cog_threshold, 0, 1, hi_open=True)
        _check("wfs.read_noise_e", self.read_noise_e, 0, 1e3)
        _check_choice("wfs.photon_noise", self.photon_noise, ("poisson", "gaussian", "none"))
        _check_choice("wfs.mode", self.mode, ("diffractive", "geometric"))


@dataclass(frozen=True)
class GuideStarConfig:
    """Natural guide star photometry as OOMAO defines the R band (design §1).

    photons per second per m² = zero_point * 10**(-0.4 * magnitude) * throughput; OOMAO's
    R-band zero point is 4.0e12/368 photons s⁻¹ m⁻² (its band table divides by 368).
    """

    magnitude: float = 8.0
    band: str = "R"
    wavelength_m: float = 640e-9
    bandwidth_m: float = 150e-9
    zero_point_photons_per_s_m2: float = 4.0e12 / 368.0
    throughput: float = 1.0

    def __post_init__(self) -> None:
        _check("guide_star.magnitude", self.magnitude, -5, 30)
        _check("guide_star.wavelength_m", self.wavelength_m, 1e-7, 1e-5)
        _check("guide_star.bandwidth_m", self.bandwidth_m, 0, 1e-5, lo_open=True)
        _check("guide_star.zero_point_photons_per_s_m2", self.zero_point_photons_per_s_m2, 0, None, lo_open=True)
        _check("guide_star.throughput", self.throughput, 0, 1, lo_open=True)


@dataclass(frozen=True)
class DMConfig:
    """Fried-geometry DM with Gaussian influence functions.

    ``weak_actuators``: how actuators the WFS barely sees are handled (design §1 decision):
    ``slave`` (default) ties each to the mean of its well-seen neighbours, so the command
    space holds no direction that photon noise can drive away unseen; ``none`` leaves them
    free (for contrast). ``weak_threshold`` is the fraction of the median interaction-matrix
    column norm below which an actuator counts as weakly seen; the default 0.6 lies in the
    gap between the 20 outermost actuators of the Gemini pupil (0.50–0.53 of the median)
    and the next ring (0.68).
    """

    n_actuators: int = 17
    coupling: float = 0.35
    weak_actuators: str = "slave"
    weak_threshold: float = 0.6

    def __post_init__(self) -> None:
        _check_int("dm.n_actuators", self.n_actuators, 3, 257)
        _check("dm.coupling", self.coupling, 0, 1, lo_open=True, hi_open=True)
        _check_choice("dm.weak_actuators", self.weak_actuators, ("slave", "none"))
        _check("dm.weak_threshold", self.weak_threshold, 0, 1)


@dataclass(frozen=True)
class CalibrationConfig:
    """Interaction and command matrices.

    ``poke_nm``: push–pull amplitude (noise-free); ``max_condition``: singular values of D
    below sigma_max/max_condition are filtered from the pseudo-inverse (waffle and badly seen
    modes are the smallest); ``filter_waffle`` removes the Fried waffle mode explicitly.
    ``wfs_detector_pixels``: the Shack–Hartmann field (Nyquist pixels) the interaction matrix
    is measured with; None, the sensor's own. Set to the system's 8 with a wider sensor field,
    it keeps D and M, and so every predictor fitted on them, while the sensor sees more of
    the spot (the r0 sweep; **decision**).
    """

    poke_nm: float = 20.0
    max_condition: float = 30.0
    filter_waffle: bool = True
    wfs_detector_pixels: int | None = None

    def __post_init__(self) -> None:
        _check("calibration.poke_nm", self.poke_nm, 0, 500, lo_open=True)
        _check("calibration.max_condition", self.max_condition, 1, 1e8)
        if self.wfs_detector_pixels is not None:
            _check_int("calibration.wfs_detector_pixels", self.wfs_detector_pixels, 2, 64)


@dataclass(frozen=True)
class ScienceConfig:
    """On-axis science camera. ``padding`` >= 2: PSF sampled at lambda/(padding*D)."""

    wavelength_m: float = 2.2e-6
    padding: int = 2
    psf_half_width: int = 16  # PSF core pixels each side of the axis kept per frame

    def __post_init__(self) -> None:
        _check("science.wavelength_m", self.wavelength_m, 1e-7, 1e-4)
        _check_int("science.padding", self.padding, 2, 16)
        _check_int("science.psf_half_width", self.psf_half_width, 1, 512)


@dataclass(frozen=True)
class LoopConfig:
    """Loop timing and the classical controller."""

    frame_rate_hz: float = 800.0
    delay_frames: int = 2
    gain: float = 0.35
    burn_in_frames: int = 100
    steps: int = 500

    def __post_init__(self) -> None:
        _check("loop.frame_rate_hz", self.frame_rate_hz, 0, 1e6, lo_open=True)
        _check_int("loop.delay_frames", self.delay_frames, 0, 100)
        _check("loop.gain", self.gain, 0, 2, lo_open=True, hi_open=True)
        _check_int("loop.burn_in_frames", self.burn_in_frames, 0)
        _check_int("loop.steps", self.steps, 1)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.frame_rate_hz


@dataclass(frozen=True)
class SystemConfig:
    """The whole AO system."""

    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    guide_star: GuideStarConfig = field(default_factory=GuideStarConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    pixels_per_subaperture: int = 8  # pupil pixels per subaperture and axis

    def __post_init__(self) -> None:
        _check_int("pixels_per_subaperture", self.pixels_per_subaperture, 2, 64)
        if self.dm.n_actuators != self.wfs.n_subapertures + 1:
            raise ValueError(
                f"dm.n_actuators = {self.dm.n_actuators} does not fit Fried geometry with "
                f"wfs.n_subapertures = {self.wfs.n_subapertures}: it must be n_subapertures + 1 "
                f"= {self.wfs.n_subapertures + 1}")
        for name, px in (("wfs.detector_pixels", self.wfs.detector_pixels),
                         ("calibration.wfs_detector_pixels", self.calibration.wfs_detector_pixels)):
            if self.wfs.mode == "diffractive" and px is not None and px > 2 * self.pixels_per_subaperture:
                raise ValueError(f"{name} = {px} exceeds the Nyquist field of 2 * pixels_per_subaperture = "
                                 f"{2 * self.pixels_per_subaperture}")

    # --- derived quantities -------------------------------------------------------------
    @property
    def n_pupil_px(self) -> int:
        return self.wfs.n_subapertures * self.pixels_per_subaperture

    @property
    def pixel_scale_m(self) -> float:
        return self.telescope.diameter_m / self.n_pupil_px

    @property
    def subaperture_m(self) -> float:
        return self.telescope.diameter_m / self.wfs.n_subapertures

    def with_overrides(self, overrides: dict[str, Any] | None = None, **kw: Any) -> "SystemConfig":
        """A copy with fields replaced by dotted name, e.g. ``{"atmosphere.r0_m": 0.1}``."""
        items = dict(overrides or {})
        items.update({k.replace("__", "."): v for k, v in kw.items()})
        names = {f.name for f in dataclasses.fields(self)}
        top: dict[str, Any] = {}
        sections: dict[str, dict[str, Any]] = {}
        for key, value in items.items():
            parts = key.split(".")
            if parts[0] not in names or len(parts) > 2:
                raise ValueError(f"unknown configuration field {key!r}")
            if isinstance(value, list):
                value = tuple(value)
            if len(parts) == 1:
                top[parts[0]] = value
                continue
            section = getattr(self, parts[0])
            if parts[1] not in {f.name for f in dataclasses.fields(section)}:
                raise ValueError(f"unknown configuration field {key!r}; {parts[0]} has "
                                 f"{', '.join(f.name for f in dataclasses.fields(section))}")
            sections.setdefault(parts[0], {})[parts[1]] = value
        # fields of one section change together (e.g. all per-layer tuples of a new atmosphere)
        for name, changes in sections.items():
            top[name] = dataclasses.replace(getattr(self, name), **changes)
        return dataclasses.replace(self, **top)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SystemConfig":
        kinds = {f.name: f.type for f in dataclasses.fields(cls)}
        sections = {
            "telescope": TelescopeConfig, "atmosphere": AtmosphereConfig, "wfs": WFSConfig,
            "guide_star": GuideStarConfig, "dm": DMConfig, "calibration": CalibrationConfig,
            "science": ScienceConfig, "loop": LoopConfig,
        }
        kw: dict[str, Any] = {}
        for name, value in d.items():
            if name not in kinds:
                raise ValueError(f"unknown configuration section {name!r}")
            if name in sections:
                kw[name] = sections[name](**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
            else:
                kw[name] = value
        return cls(**kw)

    @classmethod
    def from_json(cls, s: str) -> "SystemConfig":
        return cls.from_dict(json.loads(s))


PRESETS: dict[str, SystemConfig] = {"gemini": SystemConfig()}


def preset(name: str = "gemini", overrides: dict[str, Any] | None = None) -> SystemConfig:
    """The named system preset with optional dotted overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name].with_overrides(overrides)
