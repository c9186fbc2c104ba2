"""AOT telemetry in and out: one simulation's slopes as an Adaptive Optics Telemetry file.

AOT (Adaptive Optics Telemetry, a FITS-based standard; ``aotpy`` reads and writes it) describes
an AO system and what it recorded. This module writes one simulation (of a campaign, or of a
run of :meth:`~aocompanion.sim.loop.AOSystem.run`) as one AOT file and reads such a file back
as a :class:`Recording`, so that an observatory can feed its own telemetry to the predictors
(:class:`TelemetrySamples`, evaluated by ``aoc evaluate --telemetry``) and read ours.

What a file holds (names as aotpy spells them):

- the main telescope (diameter, central obstruction, pupil mask), the natural guide star, the
  atmosphere (r0 at 500 nm, the layers' heights, Cn² weights, L0, wind speeds and directions);
- the Shack–Hartmann sensor ``wfs``: the valid-subaperture mask (its cells hold each valid
  subaperture's index in the measurement vector, -1 elsewhere), the wavelength, the detector's
  pixel scale and pixels per subaperture, and ``measurements`` [t, 2, s_v] in arcsec (axis 0 x,
  1 y). They are the **pseudo-open-loop** slopes s(t) = s_res(t) + D c(t) the predictors take,
  marked ``AOCKIND = 'pseudo-open-loop'`` (AOT has no field for POL slopes);
- for a simulation, the truth the networks are scored against: the best-fit slopes
  s*(t) = D F⁺ Φ(t) (design §3), the noise-free slopes of the DM-fittable part of the
  atmosphere, as the measurements of a second, ideal sensor ``best-fit`` (``AOCKIND = 'best-fit'``);
- the deformable mirror (valid actuators and their positions, m), and the control loop: frame
  rate, delay (2 frames: the command computed from frame t's slopes is on the mirror from t + 2),
  the interaction matrix D [s_v, 2, a_v] in arcsec per m of command and the command matrix
  [a_v, 2, s_v] in m per arcsec (float32, as the simulator uses them);
- frame numbers (and timestamps, frame / frame rate) of every recorded frame: a campaign's
  windows are runs of consecutive frames with gaps between them;
- in the header, the system configuration (JSON) and the simulation's magnitude, photons per
  subaperture per frame and seed (``NGSRMAG``, ``PHOTSUB``, ``AOCSEED``).

A file from elsewhere whose measurements are residual slopes (no ``AOCKIND``, or
``'residual'``) is read as POL slopes when its loop records the commands and the interaction
matrix: s(t) = s_res(t) + D c(t − delay), the command sent ``delay`` frames earlier being the
one on the mirror (frames without one are dropped).

``aotpy`` is an optional dependency (``pip install 'aocompanion[aot]'``); it is imported where
it is used, so that the rest of the package works without it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zarr
from torch.utils.data import Dataset

from aocompanion.artefacts.progress import tqdm
from aocompanion.artefacts.provenance import VERSION
from aocompanion.data.samples import split_simulations
from aocompanion.data.store import _quiet_zarr, open_store
from aocompanion.sim.config import SystemConfig
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.protocol import slopes_to_maps
from aocompanion.sim.wfs import ARCSEC_PER_RAD

log = logging.getLogger(__name__)

KIND_KEY = "AOCKIND"
POL, BEST_FIT, RESIDUAL = "pseudo-open-loop", "best-fit", "residual"
WFS_UID, TRUTH_UID = "wfs", "best-fit"


def _aotpy():
    """aotpy, or ImportError saying how to get it (an optional dependency)."""
    try:
        import aotpy
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("AOT telemetry needs aotpy: pip install 'aocompanion[aot]'") from err
    return aotpy


@dataclass(frozen=True)
class Recording:
    """One simulation's (or one AOT file's) slopes, in this project's layout.

    pol_slopes : [T, n_slopes] float32 arcsec, x block then y block over the valid subapertures
        in row-major order of ``mask`` (``sim.protocol.slopes_to_maps``).
    best_fit_slopes : [T, n_slopes] float32 arcsec, or None when the file has no truth.
    frame_numbers : [T] int64, strictly increasing; consecutive runs are the windows.
    mask : [n_sub, n_sub] bool, the valid subapertures.
    magnitude : the guide star's R magnitude, or None when unknown.
    """

    pol_slopes: np.ndarray
    best_fit_slopes: np.ndarray | None
    frame_numbers: np.ndarray
    mask: np.ndarray
    frame_rate_hz: float
    delay_frames: float
    magnitude: float | None = None
    photons_per_subap: float | None = None
    seed: int | None = None
    r0_m: float | None = None
    L0_m: float | None = None
    wind_speed_mps: tuple[float, ...] = ()
    wind_dir_deg: tuple[float, ...] = ()
    source: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        T = len(self.frame_numbers)
        nv = int(np.asarray(self.mask).sum())
        if self.pol_slopes.shape != (T, 2 * nv):
            raise ValueError(f"pol_slopes has shape {self.pol_slopes.shape}; expected ({T}, {2 * nv}) for {T} frames "
                             f"and {nv} valid subapertures")
        if self.best_fit_slopes is not None and self.best_fit_slopes.shape != self.pol_slopes.shape:
            raise ValueError(f"best_fit_slopes has shape {self.best_fit_slopes.shape}, pol_slopes "
                             f"{self.pol_slopes.shape}")
        if T > 1 and not np.all(np.diff(self.frame_numbers) > 0):
            raise ValueError("frame_numbers must be strictly increasing")

    def windows(self) -> list[slice]:
        """Runs of consecutive frame numbers, as slices of the frame axis."""
        if len(self.frame_numbers) == 0:
            return []
        cut = np.flatnonzero(np.diff(self.frame_numbers) != 1) + 1
        bounds = np.concatenate([[0], cut, [len(self.frame_numbers)]])
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


# --- from this project's data ----------------------------------------------------------


def campaign_recordings(store_path: str | os.PathLike, sims: Sequence[int], *, in_lock_only: bool = True) -> list[Recording]:
    """The recordings of campaign simulations ``sims``: their windows' POL and best-fit slopes
    (only the windows where the classical loop was in lock with ``in_lock_only``, as the
    training samples use), frame numbers and drawn parameters."""
    store = open_store(store_path)
    loop_cfg = SystemConfig.from_json(store.system_config_json).loop
    missing = [int(s) for s in sims if not store.written[int(s)]]
    if missing:
        raise ValueError(f"simulations {missing[:5]} of {store_path} are not written")
    with _quiet_zarr():
        g = zarr.open_group(str(store_path), mode="r")
        mask = np.asarray(g["valid_mask"][:], dtype=bool)
        frame_index = np.asarray(g["frame_index"][:])
        in_lock = np.asarray(g["in_lock"][:], dtype=bool)
        params = {k: np.asarray(g[k][:]) for k in ("magnitude", "photons_per_subap", "seed", "r0_m", "L0_m",
                                                   "wind_speed_mps", "wind_dir_deg")}
        pol_arr, best_arr = g["pol_slopes"], g["best_fit_slopes"]
        out = []
        for s in sims:
            s = int(s)
            use = in_lock[s] if in_lock_only else np.ones(in_lock.shape[1], dtype=bool)
            pol = np.asarray(pol_arr[s])[use]  # [W, F, 2, n, n]
            best = np.asarray(best_arr[s])[use]
            W, F = pol.shape[:2]
            out.append(Recording(
                pol_slopes=_flat(pol.reshape(W * F, 2, *mask.shape), mask),
                best_fit_slopes=_flat(best.reshape(W * F, 2, *mask.shape), mask),
                frame_numbers=frame_index[use].reshape(-1).astype(np.int64), mask=mask,
                frame_rate_hz=loop_cfg.frame_rate_hz, delay_frames=float(loop_cfg.delay_frames),
                magnitude=float(params["magnitude"][s]), photons_per_subap=float(params["photons_per_subap"][s]),
                seed=int(params["seed"][s]), r0_m=float(params["r0_m"][s]), L0_m=float(params["L0_m"][s]),
                wind_speed_mps=tuple(float(v) for v in params["wind_speed_mps"][s]),
                wind_dir_deg=tuple(float(v) for v in params["wind_dir_deg"][s]),
                source=f"{Path(store_path).name} simulation {s}", extra={"AOCSIM": s}))
    return out


def _flat(maps: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[T, 2, n, n] maps -> [T, n_slopes] (x block then y block, row-major over the mask)."""
    v = maps.reshape(maps.shape[0], 2, -1)[:, :, mask.reshape(-1)]
    return np.ascontiguousarray(v.reshape(maps.shape[0], -1), dtype=np.float32)


def run_recordings(ds) -> list[Recording]:
    """The recordings of a run's Dataset (:meth:`AOSystem.run` with recorded frames), one per
    simulation."""
    if ds.sizes.get("record_frame", 0) == 0:
        raise ValueError("the run recorded no frames (record_frames=[]): nothing to write as telemetry")
    cfg = SystemConfig.from_json(ds.attrs["config_json"])
    mask = _mask_from_run(ds, cfg)
    frames = np.asarray(ds.record_frame.values, dtype=np.int64)
    return [Recording(
        pol_slopes=np.asarray(ds.pol_slopes.values[i], dtype=np.float32),
        best_fit_slopes=np.asarray(ds.best_fit_slopes.values[i], dtype=np.float32),
        frame_numbers=frames, mask=mask, frame_rate_hz=float(ds.attrs["frame_rate_hz"]),
        delay_frames=float(ds.attrs["delay_frames"]), magnitude=float(ds.magnitude.values[i]),
        photons_per_subap=float(ds.photons_per_subap.values[i]), seed=int(ds.seed.values[i]),
        r0_m=float(ds.r0_m.values[i]), L0_m=float(ds.L0_m.values[i]),
        wind_speed_mps=tuple(float(v) for v in ds.wind_speed_mps.values[i]),
        wind_dir_deg=tuple(float(v) for v in ds.wind_dir_deg.values[i]),
        source=f"run of {ds.attrs.get('controller', '?')}, simulation {i}",
        extra={"AOCCTRL": str(ds.attrs.get("controller", "")), "STREHLK": float(ds.strehl_k.values[i])})
        for i in range(ds.sizes["sim"])]


def _mask_from_run(ds, cfg) -> np.ndarray:
    n = cfg.wfs.n_subapertures
    sub = np.asarray(ds.slope_subaperture.values)[: ds.sizes["slope"] // 2]
    mask = np.zeros(n * n, dtype=bool)
    mask[sub] = True
    return mask.reshape(n, n)


# --- AOT ----------------------------------------------------------------------------------


def to_aot(system, rec: Recording):
    """The ``aotpy.AOSystem`` describing ``system`` (an :class:`~aocompanion.sim.loop.AOSystem`)
    and holding ``rec`` (module docstring)."""
    aotpy = _aotpy()
    cfg = system.cfg
    mask = np.asarray(system.wfs.valid.cpu().numpy(), dtype=bool)
    if not np.array_equal(mask, rec.mask):
        raise ValueError("the recording's valid-subaperture mask is not the system's")
    nv, na = int(mask.sum()), int(system.dm.n_act)
    T = len(rec.frame_numbers)

    time = aotpy.Time(uid="frames", frame_numbers=[int(f) for f in rec.frame_numbers],
                      timestamps=[float(f) / rec.frame_rate_hz for f in rec.frame_numbers])
    sub_mask = np.full(mask.size, -1, dtype=np.int32)
    sub_mask[mask.reshape(-1)] = np.arange(nv, dtype=np.int32)
    subaperture_mask = aotpy.Image("SUBAPERTURE_MASK", sub_mask.reshape(mask.shape))

    def slopes_image(name: str, flat: np.ndarray, kind: str, comment: str):
        return aotpy.Image(name, np.ascontiguousarray(flat.reshape(T, 2, nv), dtype=np.float32), unit="arcsec",
                           time=time, metadata=[aotpy.Metadatum(KIND_KEY, kind, comment)])

    pupil = aotpy.Image("PUPIL_MASK", (system.pupil.cpu().numpy() > 0.5).astype(np.int32))
    telescope = aotpy.MainTelescope(uid="telescope", enclosing_diameter=cfg.telescope.diameter_m,
                                    inscribed_diameter=cfg.telescope.diameter_m,
                                    obstruction_diameter=cfg.telescope.diameter_m * cfg.telescope.obstruction_ratio,
                                    pupil_mask=pupil)
    ngs = aotpy.NaturalGuideStar(uid="ngs")
    detector = aotpy.Detector(uid="wfs-detector", pixel_scale=float(system.wfs.pixel_scale_rad),
                              frame_rate=rec.frame_rate_hz, integration_time=1.0 / rec.frame_rate_hz,
                              readout_noise=float(cfg.wfs.read_noise_e))
    wfs = aotpy.ShackHartmann(
        uid=WFS_UID, source=ngs, n_valid_subapertures=nv, subaperture_mask=subaperture_mask,
        subaperture_size=float(cfg.wfs.detector_pixels), wavelength=float(cfg.wfs.wavelength_m),
        centroiding_algorithm=f"centre of gravity above {cfg.wfs.cog_threshold:g} of the subaperture's peak",
        detector=detector,
        measurements=slopes_image("WFS_MEASUREMENTS", rec.pol_slopes, POL, "s_res(t) + D c(t), arcsec"))
    sensors = [wfs]
    if rec.best_fit_slopes is not None:
        sensors.append(aotpy.ShackHartmann(
            uid=TRUTH_UID, source=ngs, n_valid_subapertures=nv, subaperture_mask=subaperture_mask,
            wavelength=float(cfg.wfs.wavelength_m),
            measurements=slopes_image("BEST_FIT_SLOPES", rec.best_fit_slopes, BEST_FIT,
                                      "D F+ Phi(t): noise-free, DM-fittable part")))
    pos = system.dm.positions_m.cpu().numpy()  # [a_v, 2]: (row y, column x), m
    dm = aotpy.DeformableMirror(uid="dm", telescope=telescope, n_valid_actuators=na,
                                actuator_coordinates=[aotpy.Coordinates(float(p[1]), float(p[0])) for p in pos])
    D = system.calibration.interaction_matrix.detach().double().cpu().numpy()  # [2 nv, na] arcsec per nm
    M = system.calibration.command_matrix.detach().double().cpu().numpy()  # [na, 2 nv] nm per arcsec
    loop = aotpy.ControlLoop(
        uid="loop", input_sensor=wfs, commanded_corrector=dm, framerate=rec.frame_rate_hz,
        delay=float(rec.delay_frames), time=time,
        interaction_matrix=aotpy.Image("INTERACTION_MATRIX", (D * 1e9).reshape(2, nv, na).transpose(1, 0, 2).astype(np.float32),
                                       unit="arcsec/m"),
        control_matrix=aotpy.Image("CONTROL_MATRIX", (M * 1e-9).reshape(na, 2, nv).astype(np.float32),
                                   unit="m/arcsec"))
    L = len(rec.wind_speed_mps)
    atm = []
    if rec.r0_m is not None:
        def per_layer(name, values, unit=None):
            return aotpy.Image(name, np.asarray(values, dtype=np.float64).reshape(1, L), unit=unit)

        atm.append(aotpy.AtmosphericParameters(
            uid="atmosphere", wavelength=cfg.atmosphere.r0_wavelength_m, r0=[rec.r0_m],
            layers_relative_weight=per_layer("LAYERS_WEIGHT", cfg.atmosphere.cn2_fractions),
            layers_height=per_layer("LAYERS_HEIGHT", cfg.atmosphere.altitudes_m, "m"),
            layers_l0=per_layer("LAYERS_L0", [rec.L0_m] * L, "m"),
            layers_wind_speed=per_layer("LAYERS_WIND_SPEED", rec.wind_speed_mps, "m/s"),
            layers_wind_direction=per_layer("LAYERS_WIND_DIRECTION", rec.wind_dir_deg, "deg")))
    # FITS cards are 80 characters: short comments, and the source cut to fit
    meta = [aotpy.Metadatum("AOCVERS", VERSION, "aocompanion version that wrote it"),
            aotpy.Metadatum("WINDDIR", "ccw from +x", "where the screens move, from pupil +x"),
            aotpy.Metadatum("SOURCE", rec.source[:64])]
    for key, value, comment in (("NGSRMAG", rec.magnitude, "guide star R magnitude"),
                                ("PHOTSUB", rec.photons_per_subap, "photons/full subaperture/frame"),
                                ("AOCSEED", rec.seed, "simulator noise seed")):
        if value is not None:
            meta.append(aotpy.Metadatum(key, value, comment))
    meta += [aotpy.Metadatum(k, v) for k, v in rec.extra.items()]
    return aotpy.AOSystem(ao_mode="SCAO", name="aocompanion simulated 8 m telescope", config=cfg.to_json(),
                          main_telescope=telescope, sources=[ngs], wavefront_sensors=sensors,
                          wavefront_correctors=[dm], loops=[loop], atmosphere_params=atm, metadata=meta)


def write_aot(path: str | os.PathLike, system, rec: Recording, *, overwrite: bool = False) -> Path:
    """Write ``rec`` as the AOT FITS file ``path`` (``.fits``); returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".fits":
        raise ValueError(f"path = {str(path)!r}: an AOT file ends in .fits")
    to_aot(system, rec).write_to_file(path, overwrite=overwrite)
    return path


def read_aot(path: str | os.PathLike) -> Recording:
    """The :class:`Recording` of the AOT file ``path``: its POL slopes (read as written, or
    rebuilt from residual measurements and commands), the best-fit slopes when the file has
    them, frame numbers and what the header says of the guide star (module docstring).
    ValueError naming what is missing or not understood."""
    aotpy = _aotpy()
    from aotpy.io.fits._file import AOTVerificationException  # not re-exported by aotpy.io.fits

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no AOT file at {path}")
    try:
        sysm = aotpy.AOSystem.read_from_file(path, file_type="fits")  # whatever the name ends in
    except OSError as err:  # astropy: not a FITS file
        raise ValueError(f"{path} is not a FITS file ({err})") from err
    except AOTVerificationException as err:  # a FITS file, but not AOT (or a damaged one)
        raise ValueError(f"{path} is not a readable AOT file: {err}") from err
    sensors = [w for w in sysm.wavefront_sensors if isinstance(w, aotpy.ShackHartmann) and w.measurements is not None]
    kind = {w.uid: w.measurements.metadata_to_dict().get(KIND_KEY, RESIDUAL) for w in sensors}
    wfs = next((w for w in sensors if kind[w.uid] in (POL, RESIDUAL)), None)
    if wfs is None:
        raise ValueError(f"{path}: no Shack-Hartmann sensor with measurements")
    truth = next((w for w in sensors if kind[w.uid] == BEST_FIT), None)
    if wfs.subaperture_mask is None:
        raise ValueError(f"{path}: sensor {wfs.uid!r} has no subaperture_mask")
    order, mask = _subaperture_order(wfs)
    loop = next((lp for lp in sysm.loops if isinstance(lp, aotpy.ControlLoop) and lp.input_sensor is wfs), None)
    if loop is None or loop.framerate is None:
        raise ValueError(f"{path}: no control loop with a frame rate reads sensor {wfs.uid!r}")
    delay = float(loop.delay) if loop.delay is not None else 0.0
    pol = _arcsec(wfs.measurements, wfs, path)[:, :, order]  # [T, 2, nv] our order
    frames = _frame_numbers(wfs.measurements, len(pol))
    if kind[wfs.uid] == RESIDUAL:
        pol, frames = _pol_from_residual(pol, frames, loop, order, delay, path)
    best = None
    if truth is not None:
        best = _arcsec(truth.measurements, truth, path)[:, :, order]
        tf = _frame_numbers(truth.measurements, len(best))
        keep = np.isin(tf, frames)
        best = best[keep]
        if not np.array_equal(tf[keep], frames):
            raise ValueError(f"{path}: the best-fit slopes do not cover the frames of the measurements")
    md = {m.key: m.value for m in sysm.metadata}

    def opt(key, cast):
        return None if md.get(key) is None else cast(md[key])

    atm = sysm.atmosphere_params[0] if sysm.atmosphere_params else None
    T = len(frames)
    return Recording(
        pol_slopes=np.ascontiguousarray(pol.reshape(T, -1), dtype=np.float32),
        best_fit_slopes=None if best is None else np.ascontiguousarray(best.reshape(T, -1), dtype=np.float32),
        frame_numbers=frames, mask=mask, frame_rate_hz=float(loop.framerate), delay_frames=delay,
        magnitude=opt("NGSRMAG", float), photons_per_subap=opt("PHOTSUB", float), seed=opt("AOCSEED", int),
        r0_m=float(atm.r0[0]) if atm is not None and atm.r0 else None,
        L0_m=float(atm.layers_l0.data.reshape(-1)[0]) if atm is not None and atm.layers_l0 is not None else None,
        wind_speed_mps=tuple(atm.layers_wind_speed.data.reshape(-1).tolist()) if atm is not None and atm.layers_wind_speed is not None else (),
        wind_dir_deg=tuple(atm.layers_wind_direction.data.reshape(-1).tolist()) if atm is not None and atm.layers_wind_direction is not None else (),
        source=str(path), extra={"config_json": sysm.config or ""})


def _subaperture_order(wfs) -> tuple[np.ndarray, np.ndarray]:
    """(file index of each valid subaperture in row-major order of the grid, the valid mask)."""
    grid = np.asarray(wfs.subaperture_mask.data)
    mask = grid >= 0
    order = grid[mask].astype(np.int64)  # row-major over the grid
    nv = int(wfs.n_valid_subapertures)
    if sorted(order.tolist()) != list(range(nv)):
        raise ValueError(f"sensor {wfs.uid!r}: its subaperture_mask does not number {nv} valid subapertures 0..{nv - 1}")
    return order, mask


def _arcsec(image, wfs, path) -> np.ndarray:
    """Measurements [T, 2, s_v] in arcsec, from arcsec, rad or detector pixels."""
    data = np.asarray(image.data, dtype=np.float64)
    if data.ndim != 3 or data.shape[1] != 2:
        raise ValueError(f"{path}: {image.name} has shape {data.shape}; a Shack-Hartmann's is [t, 2, s_v]")
    unit = (image.unit or "").strip().lower()
    if unit in ("arcsec", "as", '"'):
        return data
    if unit == "rad":
        return data * ARCSEC_PER_RAD
    if unit in ("pix", "pixel", "pixels") and wfs.detector is not None and wfs.detector.pixel_scale:
        return data * wfs.detector.pixel_scale * ARCSEC_PER_RAD
    raise ValueError(f"{path}: {image.name} is in {image.unit!r}; this reader takes arcsec, rad, or pix with the "
                     f"detector's pixel_scale")


def _frame_numbers(image, T: int) -> np.ndarray:
    if image.time is not None and image.time.frame_numbers:
        frames = np.asarray(image.time.frame_numbers, dtype=np.int64)
        if len(frames) != T:
            raise ValueError(f"{image.name}: {len(frames)} frame numbers for {T} frames")
        return frames
    return np.arange(T, dtype=np.int64)


def _pol_from_residual(res, frames, loop, order, delay, path):
    """s(t) = s_res(t) + D c(t - delay): the POL slopes of residual measurements [T, 2, nv]."""
    if loop.commands is None or loop.interaction_matrix is None:
        raise ValueError(f"{path}: the measurements are residual slopes and the loop lacks commands or the "
                         f"interaction matrix, so the POL slopes the predictors take cannot be formed")
    d = int(round(delay))
    if abs(delay - d) > 1e-6:
        raise ValueError(f"{path}: a delay of {delay:g} frames is not a whole number of frames")
    im = np.asarray(loop.interaction_matrix.data, dtype=np.float64)  # [s_v, 2, a_v], arcsec per m
    cmd = np.asarray(loop.commands.data, dtype=np.float64)  # [T, a_v], m
    if (loop.interaction_matrix.unit or "arcsec/m").lower() not in ("arcsec/m", "arcsec m-1"):
        raise ValueError(f"{path}: the interaction matrix is in {loop.interaction_matrix.unit!r}; arcsec/m is read")
    cframes = _frame_numbers(loop.commands, len(cmd))
    at = {int(f): i for i, f in enumerate(cframes)}
    rows = [(i, at[int(f) - d]) for i, f in enumerate(frames) if int(f) - d in at]
    if not rows:
        raise ValueError(f"{path}: no frame has the command sent {d} frames before it")
    i_res, i_cmd = map(np.asarray, zip(*rows))
    dc = np.einsum("sda,ta->tds", im, cmd[i_cmd])[:, :, order]
    return res[i_res] + dc, frames[i_res]


# --- samples --------------------------------------------------------------------------------


class TelemetrySamples(Dataset):
    """(inputs [2·history, n, n], target [2, n, n]) pairs from recordings, as
    :class:`~aocompanion.data.samples.TrainingSamples` makes them from a campaign: inputs are
    ``history`` consecutive POL frames inside one window, the target the best-fit slopes
    ``lead`` frames after the last input (or, for a file without them, the POL slopes there:
    ``target`` says which), both divided by ``scale_arcsec`` (the predictors' normalisation)
    and zero off the mask. Sample ``i`` is taken in the order (recording, window, first frame),
    the order of the campaign's samples when the recordings are its simulations in order.
    """

    def __init__(self, recordings: Sequence[Recording], scale_arcsec: float, history: int = 20, lead: int = 2):
        if not recordings:
            raise ValueError("recordings is empty")
        if not scale_arcsec > 0:
            raise ValueError(f"scale_arcsec = {scale_arcsec!r} must be > 0")
        mask = recordings[0].mask
        if any(not np.array_equal(r.mask, mask) for r in recordings):
            raise ValueError("the recordings come from sensors with different valid subapertures")
        with_truth = {r.best_fit_slopes is not None for r in recordings}
        if len(with_truth) > 1:
            raise ValueError("some recordings have best-fit slopes and some do not: score them apart")
        self.target = "best_fit_slopes" if with_truth.pop() else "pol_slopes"
        self.recordings, self.history, self.lead = list(recordings), int(history), int(lead)
        self.scale_arcsec = float(scale_arcsec)
        self.mask = torch.from_numpy(np.asarray(mask, dtype=bool).copy())
        self.split, self.path = "telemetry", ""
        index = []  # (recording, first frame index of the window, samples in it)
        for r, rec in enumerate(self.recordings):
            for w in rec.windows():
                n = (w.stop - w.start) - history - lead + 1
                if n > 0:
                    index.append((r, w.start, n))
        if not index:
            raise ValueError(f"no window of the recordings is {history + lead} frames long (history + lead)")
        self._index = index
        self._offsets = np.cumsum([0] + [n for _, _, n in index])
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        log.info("telemetry: %d recordings, %d windows, %d samples (target %s)", len(self.recordings), len(index),
                 len(self), self.target)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def magnitudes(self) -> np.ndarray:
        """Each recording's guide-star magnitude (nan where the file gives none)."""
        return np.array([np.nan if r.magnitude is None else r.magnitude for r in self.recordings])

    def sample_index(self, i: int) -> tuple[int, int, int]:
        """(recording, window, t0): sample ``i``'s inputs start at frame t0 of that window."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} outside [0, {len(self)})")
        j = int(np.searchsorted(self._offsets, i, side="right") - 1)
        r = self._index[j][0]
        w = sum(1 for k in range(j) if self._index[k][0] == r)
        return r, w, int(i - self._offsets[j])

    def _rec_maps(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        hit = self._maps.get(r)
        if hit is None:
            rec = self.recordings[r]
            target = getattr(rec, self.target)
            hit = tuple(slopes_to_maps(torch.from_numpy(a), self.mask).numpy() for a in (rec.pol_slopes, target))
            self._maps[r] = hit
        return hit

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} outside [0, {len(self)})")
        j = int(np.searchsorted(self._offsets, i, side="right") - 1)
        r, start, _ = self._index[j]
        t0 = start + int(i - self._offsets[j])
        pol, target = self._rec_maps(r)
        n = self.mask.shape[0]
        s = np.float32(self.scale_arcsec)
        x = pol[t0:t0 + self.history].reshape(2 * self.history, n, n) / s
        y = target[t0 + self.history - 1 + self.lead] / s
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)), \
            torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32))


def export_campaign(store_path: str | os.PathLike, out_dir: str | os.PathLike, *, split: str = "val",
                    sims: Sequence[int] | None = None, overwrite: bool = False, progress: bool = False) -> list[Path]:
    """Write simulations of a campaign (``sims``, default every simulation of ``split``, split as
    the training samples split it) as AOT files ``out_dir/sim<index>.fits``, their in-lock
    windows as the training samples use them; returns the paths."""
    store = open_store(store_path)
    system = AOSystem.cached(SystemConfig.from_json(store.system_config_json))
    if sims is None:
        parts = split_simulations(store.campaign.n_sims)
        sims = [int(s) for s in parts[split] if store.written[s]]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in tqdm(list(sims), desc="AOT files", unit="sim", disable=not progress):
        (rec,) = campaign_recordings(store_path, [s])
        paths.append(write_aot(out / f"sim{int(s):05d}.fits", system, rec, overwrite=overwrite))
    return paths
