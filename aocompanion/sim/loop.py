"""The AO loop timeline (design §2), batched over simulations, with a recorder to xarray.

At frame t, with Phi(t) the atmosphere and c(t) the command on the mirror:
1. residual phi(t) = Phi(t) - DM(c(t)), piston removed over the pupil
2. the WFS measures residual slopes s_res(t) with photon noise
3. POL slopes s(t) = s_res(t) + D c(t)
4. the controller turns s(t) into u(t), on the mirror from t + delay: c(t + delay) = u(t)
5. science metrics accumulate from phi(t) at K band
"""

from __future__ import annotations

import collections
import copy
import logging
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import xarray as xr

from aocompanion.artefacts.progress import tqdm
from aocompanion.artefacts.provenance import VERSION as __version__
from aocompanion.sim import kernels
from aocompanion.sim.atmosphere import LayeredAtmosphere
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.calibration import Calibration, best_fit_command, calibrate
from aocompanion.sim.config import SystemConfig
from aocompanion.sim.dm import DeformableMirror
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import ControlContext, Controller, Observation
from aocompanion.sim.pupil import pupil_transmission
from aocompanion.sim.science import PSDAccumulator, ScienceCamera
from aocompanion.sim.switch import Switched, check_same_latency, switched_name, watch
from aocompanion.sim.wfs import ShackHartmann, photons_per_subaperture

log = logging.getLogger(__name__)

_SYSTEMS: dict[tuple[str, str], "AOSystem"] = {}


@dataclass
class WindChange:
    """At ``frame``, set the winds of all simulations to speed [B, L] m/s, dir [B, L] deg."""

    frame: int
    wind_speed_mps: torch.Tensor
    wind_dir_deg: torch.Tensor


class AOSystem:
    """A calibrated AO system: pupil, WFS, DM, calibration and science camera.

    ``AOSystem.cached(cfg, device)`` reuses a system built for the same configuration.
    """

    def __init__(self, cfg: SystemConfig, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        t0 = time.perf_counter()
        self.pupil = pupil_transmission(cfg).to(self.device)
        self.wfs = ShackHartmann(cfg, self.pupil, self.device)
        self.dm = DeformableMirror(cfg, self.wfs.valid, self.device)
        self.calibration: Calibration = calibrate(cfg, self.wfs, self.dm, self.pupil)
        self.science = ScienceCamera(cfg, self.pupil, self.device)
        self.context = ControlContext(
            interaction_matrix=self.calibration.interaction_matrix,
            command_matrix=self.calibration.command_matrix,
            valid_subapertures=self.wfs.valid,
            loop_delay=cfg.loop.delay_frames,
            frame_rate_hz=cfg.loop.frame_rate_hz,
            device=self.device,
        )
        log.info("built AO system in %.2f s: %d valid subapertures, %d actuators (%d slaved), %d modes",
                 time.perf_counter() - t0, self.wfs.n_valid, self.dm.n_act,
                 int(self.calibration.weak.sum()), self.calibration.n_modes_kept)

    @classmethod
    def cached(cls, cfg: SystemConfig, device: torch.device | str = "cpu") -> "AOSystem":
        key = (cfg.to_json(), str(torch.device(device)))
        if key not in _SYSTEMS:
            _SYSTEMS[key] = cls(cfg, device)
        return _SYSTEMS[key]

    # ------------------------------------------------------------------ helpers
    @property
    def n_slopes(self) -> int:
        return 2 * self.wfs.n_valid

    def photons_per_subaperture(self, magnitude) -> torch.Tensor:
        """Photons per full subaperture per frame at the WFS for R magnitude(s)."""
        return photons_per_subaperture(self.cfg, magnitude)

    def best_fit_command(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """F+ Phi for OPD maps [B, n, n] -> [B, n_act] nm: the DM's least-squares fit."""
        return best_fit_command(self.calibration, self.dm, self.pupil, opd_nm)

    def best_fit_slopes(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """s* = D F+ Phi for OPD maps [B, n, n] -> [B, n_slopes] arcsec."""
        return matmul_right(self.best_fit_command(opd_nm), self.calibration.interaction_matrix.T)

    # the screens move by extruding one row or column per pixel crossed: beyond this many
    # pixels per frame a frame costs more than the rest of the loop together
    MAX_WIND_PX_PER_FRAME = 16.0

    def check_wind(self, wind_speed_mps: torch.Tensor) -> None:
        """ValueError when a wind moves a screen more than ``MAX_WIND_PX_PER_FRAME`` pixels a frame."""
        px = float(wind_speed_mps.max()) / self.cfg.pixel_scale_m / self.cfg.loop.frame_rate_hz
        if px > self.MAX_WIND_PX_PER_FRAME:
            limit = self.MAX_WIND_PX_PER_FRAME * self.cfg.pixel_scale_m * self.cfg.loop.frame_rate_hz
            raise ValueError(f"wind_speed_mps = {float(wind_speed_mps.max()):g} moves the screen {px:.3g} pixels per "
                             f"frame; accepted up to {self.MAX_WIND_PX_PER_FRAME:g} pixels per frame, i.e. "
                             f"[0, {limit:g}] m/s at {self.cfg.pixel_scale_m:g} m pixels and "
                             f"{self.cfg.loop.frame_rate_hz:g} Hz")

    def atmosphere(self, params: SimParams) -> LayeredAtmosphere:
        a = self.cfg.atmosphere
        if params.n_layers != a.n_layers:
            raise ValueError(f"params have {params.n_layers} layers but the configuration has {a.n_layers}")
        self.check_wind(params.wind_speed_mps)
        return LayeredAtmosphere(
            n_px=self.cfg.n_pupil_px, dx_m=self.cfg.pixel_scale_m, margin_px=a.screen_margin_px,
            r0_wavelength_m=a.r0_wavelength_m, seeds=params.seed, r0_m=params.r0_m, L0_m=params.L0_m,
            cn2_fractions=torch.tensor(a.cn2_fractions), wind_speed_mps=params.wind_speed_mps,
            wind_dir_deg=params.wind_dir_deg, device=self.device)

    # ------------------------------------------------------------------ the loop
    def _check_run(self, steps, burn_in, record_frames):
        cfg = self.cfg
        steps = cfg.loop.steps if steps is None else int(steps)
        burn_in = cfg.loop.burn_in_frames if burn_in is None else int(burn_in)
        if steps < 1:
            raise ValueError(f"steps = {steps} must be >= 1")
        if not 0 <= burn_in < steps:
            raise ValueError(f"burn_in = {burn_in} must be in [0, steps) = [0, {steps})")
        record = np.arange(steps) if record_frames is None else np.asarray(sorted(set(int(f) for f in record_frames)), dtype=int)
        if record.size and (record.min() < 0 or record.max() >= steps):
            raise ValueError(f"record_frames must lie in [0, {steps})")
        return steps, burn_in, record

    def _delay(self, controller: Controller) -> int:
        delay = controller.latency if controller.latency is not None else self.cfg.loop.delay_frames
        if delay == 0 and controller.latency != 0:
            raise ValueError("loop.delay_frames = 0 leaves no time to measure before the command; "
                             "only zero-latency reference controllers (the oracle) run without delay")
        return delay

    def run(self, params: SimParams, controller: Controller, steps: int | None = None, *,
            burn_in: int | None = None, record_frames=None, warmup: Controller | None = None,
            switch_frame: int | None = None, psd: bool = False, wind_changes: list[WindChange] | None = None,
            progress: bool = False, noise: bool = True) -> xr.Dataset:
        """Run B closed loops for ``steps`` frames and return the record as an xarray Dataset.

        Parameters
        ----------
        params : per-simulation parameters (B simulations).
        controller : the controller (see ``aocompanion.sim.protocol``).
        steps, burn_in : frames to run and frames excluded from long-exposure metrics
            (defaults from ``cfg.loop``).
        record_frames : frame indices at which POL, residual and best-fit slopes are kept
            (default: all frames; pass ``[]`` to keep none).
        warmup, switch_frame : run ``warmup`` until ``switch_frame``, then ``controller``.
        psd : accumulate the residual-phase PSD after burn-in.
        wind_changes : wind updates during the run.
        """
        steps, burn_in, record = self._check_run(steps, burn_in, record_frames)
        if warmup is not None:
            if switch_frame is None:
                switch_frame = burn_in
            controller = Switched(warmup, controller, switch_frame)
        delay = self._delay(controller)
        controller.reset(self.context, params.batch)
        state = _LoopState(self, params, steps, burn_in, record, delay, psd, wind_changes, noise)
        bar = tqdm(range(steps), desc=f"AO loop ({controller.name}, B={params.batch})", disable=not progress,
                   leave=False)
        with torch.no_grad(), kernels.compile_settings():
            for t in bar:
                state.frame(t, controller)
        return state.finish(controller.name)

    def run_forked(self, params: SimParams, warmup: Controller, controllers, steps: int | None = None, *,
                   switch_frame: int, burn_in: int | None = None, record_frames=None, psd: bool = False,
                   wind_changes: list[WindChange] | None = None, noise: bool = True, references=(),
                   on_frame=None):
        """``run(params, c, warmup=<a fresh copy of warmup>, switch_frame=...)`` for each ``c`` of
        ``controllers``, and ``run(params, r)`` for each ``r`` of ``references``, bit for bit,
        with the atmosphere simulated once and the warm-up frames once.

        Every run under a warm-up controller is the same simulation until ``switch_frame``: the
        controller that takes over only watches (``Switched``). So the loop runs those frames
        once under ``warmup``, keeps their observations, and forks its state at the switch;
        each controller is reset, shown the kept observations in order (``step``, or
        ``observe`` where it has one, as under ``Switched``), and runs the rest of its loop
        from its own copy of the state. The atmosphere does not depend on the control, so one
        phase screen per frame serves every run: the forks and the references (controllers run
        from frame 0, e.g. the zero-latency oracle) step frame by frame side by side.

        controllers : the controllers (each is reset at the switch).
        references : controllers run on their own from frame 0 (reset at the start).
        on_frame : called with ``t`` after frame ``t`` of every run (progress reporting).
        Yields one Dataset per controller, then one per reference, in order (a generator; the
        runs advance together, so every Dataset is made at the end).
        """
        steps, burn_in, record = self._check_run(steps, burn_in, record_frames)
        switch_frame = int(switch_frame)
        if not 0 <= switch_frame < steps:
            raise ValueError(f"switch_frame = {switch_frame} must be in [0, steps) = [0, {steps})")
        delay = self._delay(warmup)
        if delay == 0:
            raise ValueError("run_forked needs a warm-up controller with a loop delay (latency > 0)")
        controllers, references = list(controllers), list(references)
        for ctrl in controllers:
            check_same_latency(warmup, ctrl)
        B = params.batch
        warmup.reset(self.context, B)
        trunk = _LoopState(self, params, steps, burn_in, record, delay, psd, wind_changes, noise)
        refs = []
        for ref in references:
            ref_delay = self._delay(ref)
            ref.reset(self.context, B)
            refs.append(_LoopState(self, params, steps, burn_in, record, ref_delay, psd, wind_changes, noise,
                                   atmosphere=False))
        kept: list[Observation] = []
        forks = []
        with torch.no_grad(), kernels.compile_settings():
            for t in range(steps):
                phi = trunk.phase(t)
                if t < switch_frame:
                    kept.append(trunk.frame(t, warmup, phi))
                else:
                    if t == switch_frame:
                        for ctrl in controllers:
                            forks.append(trunk.clone(atmosphere=False))
                            ctrl.reset(self.context, B)
                            for obs in kept:
                                watch(ctrl, obs)
                        kept.clear()
                    for fork, ctrl in zip(forks, controllers):
                        fork.frame(t, ctrl, phi)
                for state, ref in zip(refs, references):
                    state.frame(t, ref, phi)
                if on_frame is not None:
                    on_frame(t)
        # the shared frames (the atmosphere; the warm-up for the forks) count for every run
        for fork, ctrl in zip(forks, controllers):
            fork.seconds += trunk.seconds
            yield fork.finish(switched_name(warmup, ctrl, switch_frame))
        for state, ref in zip(refs, references):
            state.seconds += trunk.sky_seconds
            yield state.finish(ref.name)

    # ------------------------------------------------------------------ recorder
    def _dataset(self, params, controller_name, record, pol, res, fit, rms, ol_rms, cmd_rms, cmd_max, strehl_frame,
                 psf_long, strehl, marechal, photons, burn_in, seconds, psd_acc, delay) -> xr.Dataset:
        cfg = self.cfg
        B, steps = rms.shape
        h = cfg.science.psf_half_width
        psf_ax = (np.arange(2 * h) - h) * self.science.psf_pixel_arcsec
        slope_axis = np.array(["x"] * self.wfs.n_valid + ["y"] * self.wfs.n_valid)
        sub = self.wfs.valid_index.cpu().numpy()
        data = {
            "pol_slopes": (("sim", "record_frame", "slope"), pol.numpy(),
                           {"units": "arcsec", "long_name": "pseudo-open-loop slopes s(t) = s_res(t) + D c(t)"}),
            "residual_slopes": (("sim", "record_frame", "slope"), res.numpy(),
                                {"units": "arcsec", "long_name": "measured residual slopes"}),
            "best_fit_slopes": (("sim", "record_frame", "slope"), fit.numpy(),
                                {"units": "arcsec", "long_name": "best-fit slopes s*(t) = D F+ Phi(t)"}),
            "rms_nm": (("sim", "frame"), rms.numpy(),
                       {"units": "nm", "long_name": "residual RMS wavefront error over the pupil"}),
            "open_loop_rms_nm": (("sim", "frame"), ol_rms.numpy(),
                                 {"units": "nm", "long_name": "RMS of the uncorrected atmosphere (piston removed)"}),
            "command_rms_nm": (("sim", "frame"), cmd_rms.numpy(),
                               {"units": "nm", "long_name": "RMS over actuators of the command on the mirror"}),
            "command_max_nm": (("sim", "frame"), cmd_max.numpy(),
                               {"units": "nm", "long_name": "largest absolute actuator command on the mirror"}),
            "strehl_k_frame": (("sim", "frame"), strehl_frame.numpy(),
                               {"units": "1", "long_name": "instantaneous on-axis K-band Strehl"}),
            "psf_k": (("sim", "psf_y", "psf_x"), psf_long.numpy(),
                      {"units": "1", "long_name": "long-exposure K-band PSF core (diffraction peak = 1)"}),
            "strehl_k": (("sim",), strehl.numpy(),
                         {"units": "1", "long_name": "long-exposure K-band Strehl (PSF peak ratio)"}),
            "strehl_marechal": (("sim",), marechal.numpy(),
                                {"units": "1", "long_name": "Marechal estimate exp(-sigma^2) at K band"}),
        }
        if psd_acc is not None:
            data["psd"] = (("sim", "fy", "fx"), psd_acc.mean().cpu().numpy(),
                           {"units": "rad^2 (arbitrary FFT normalisation)",
                            "long_name": "residual phase PSD at K band, Hamming window"})
        coords = {
            "sim": np.arange(B),
            "frame": ("frame", np.arange(steps), {"long_name": "loop frame", "units": "1"}),
            "record_frame": ("record_frame", record, {"long_name": "frame of recorded slopes"}),
            "slope": ("slope", np.arange(2 * self.wfs.n_valid)),
            "slope_axis": ("slope", slope_axis),
            "slope_subaperture": ("slope", np.concatenate([sub, sub])),
            "psf_y": ("psf_y", psf_ax, {"units": "arcsec"}),
            "psf_x": ("psf_x", psf_ax, {"units": "arcsec"}),
            "time_s": ("frame", np.arange(steps) * cfg.loop.dt_s, {"units": "s"}),
            "r0_m": ("sim", params.r0_m.numpy(), {"units": "m", "long_name": "r0 at 500 nm"}),
            "L0_m": ("sim", params.L0_m.numpy(), {"units": "m", "long_name": "outer scale"}),
            "magnitude": ("sim", params.magnitude.numpy(), {"units": "mag", "long_name": "NGS R magnitude"}),
            "photons_per_subap": ("sim", photons.numpy().astype(np.float64),
                                  {"units": "photons/subaperture/frame", "long_name": "WFS photons per full subaperture per frame"}),
            "seed": ("sim", params.seed.numpy()),
            "wind_speed_mps": (("sim", "layer"), params.wind_speed_mps.numpy(), {"units": "m/s"}),
            "wind_dir_deg": (("sim", "layer"), params.wind_dir_deg.numpy(), {"units": "deg"}),
        }
        if psd_acc is not None:
            coords["fx"] = ("fx", psd_acc.freq.numpy(), {"units": "1/m"})
            coords["fy"] = ("fy", psd_acc.freq.numpy(), {"units": "1/m"})
        ds = xr.Dataset(data, coords=coords)
        ds.attrs.update({
            "controller": controller_name,
            "config_json": cfg.to_json(),
            "aocompanion_version": __version__,
            "burn_in_frames": int(burn_in),
            "delay_frames": int(delay),
            "frame_rate_hz": float(cfg.loop.frame_rate_hz),
            "seconds": float(seconds),
            "frames_per_s": float(B * steps / max(seconds, 1e-9)),
            "n_valid_subapertures": int(self.wfs.n_valid),
            "n_actuators": int(self.dm.n_act),
            "n_slaved_actuators": int(self.calibration.weak.sum()),
        })
        return ds


class FrameStep(NamedTuple):
    """One frame of the timeline (:meth:`_LoopState.step`): what the controller was shown
    (None for a zero-latency reference before its step), the command on the mirror [B, n_act]
    (nm), the residual OPD [B, n, n] (nm) and its metrics ([B]: RMS and open-loop RMS in nm, the
    phase variance in rad² at the science wavelength, the frame's Strehl), and the POL, residual
    and best-fit slopes [B, n_slopes] (arcsec; None where not measured)."""

    observation: Observation | None
    command: torch.Tensor
    residual: torch.Tensor
    rms_nm: torch.Tensor
    open_loop_rms_nm: torch.Tensor
    phase_var_rad2: torch.Tensor
    strehl_frame: torch.Tensor
    s_pol: torch.Tensor | None
    s_res: torch.Tensor | None
    s_star: torch.Tensor | None


class _LoopState:
    """One batch of closed loops between frames: the atmosphere, the commands in flight, the
    per-frame metrics and the long-exposure sums. ``frame`` runs one frame of the timeline
    (module docstring); ``clone`` forks the state (``AOSystem.run_forked``); ``finish``
    makes the record."""

    def __init__(self, system: AOSystem, params: SimParams, steps: int, burn_in: int, record: np.ndarray,
                 delay: int, psd: bool, wind_changes, noise: bool, atmosphere: bool = True,
                 dtype: torch.dtype = torch.float32) -> None:
        cfg = system.cfg
        self.system, self.params, self.steps, self.burn_in, self.delay, self.noise = \
            system, params, steps, burn_in, delay, noise
        self.record = record
        self.rec_pos = {int(f): i for i, f in enumerate(record)}
        B, dev = params.batch, system.device
        # atmosphere=False: the phase comes from another state's atmosphere (``frame(..., phi)``)
        self.atm = system.atmosphere(params) if atmosphere else None
        self.seeds = params.seed.to(dev)
        self.photons = system.photons_per_subaperture(params.magnitude).to(dev, torch.float32)
        # dtype: the optics' arithmetic (float64 for a gradient check, sim.differentiable.in_dtype)
        self.dtype = dtype
        self.zero_cmd = torch.zeros(B, system.dm.n_act, device=dev, dtype=dtype)
        self.queue = collections.deque([self.zero_cmd] * delay)
        self.changes = {int(w.frame): w for w in (wind_changes or [])}
        for w in self.changes.values():
            system.check_wind(torch.as_tensor(w.wind_speed_mps, dtype=torch.float64))
        n_rec = len(record)
        self.pol_rec = torch.zeros(B, n_rec, system.n_slopes)
        self.res_rec = torch.zeros(B, n_rec, system.n_slopes)
        self.fit_rec = torch.zeros(B, n_rec, system.n_slopes)
        # per-frame metrics stay on the device and are copied once at the end: no host
        # synchronisation inside the frame loop (it would bind a CUDA run)
        self.per_frame = torch.zeros(5, B, steps, device=dev)
        self.psf_sum = None
        self.var_sum = torch.zeros(B, dtype=torch.float64, device=dev)
        self.psd_acc = PSDAccumulator(cfg, system.pupil, dev) if psd else None
        self.seconds = 0.0
        self.sky_seconds = 0.0  # of it, moving the atmosphere (``phase``)

    def clone(self, atmosphere: bool = True) -> "_LoopState":
        """An independent copy (tensors copied; the system and parameters shared); without
        ``atmosphere``, the copy has none and is given the phase by ``frame``."""
        new = copy.copy(self)
        new.atm = copy.deepcopy(self.atm) if atmosphere else None
        new.queue = collections.deque(self.queue)  # commands are never changed in place
        for name in ("pol_rec", "res_rec", "fit_rec", "per_frame", "var_sum"):
            setattr(new, name, getattr(self, name).clone())
        new.psf_sum = None if self.psf_sum is None else self.psf_sum.clone()
        new.psd_acc = copy.deepcopy(self.psd_acc)
        new.seconds = new.sky_seconds = 0.0
        return new

    def phase(self, t: int) -> torch.Tensor:
        """The atmosphere moved to frame ``t`` (the wind changes applied): its piston-free OPD
        [B, n, n] nm. Called once per frame, in order."""
        t0 = time.perf_counter()
        atm, cfg = self.atm, self.system.cfg
        if atm is None:
            raise RuntimeError("this loop state has no atmosphere of its own: pass the phase to frame()")
        if t in self.changes:
            atm.set_wind(self.changes[t].wind_speed_mps, self.changes[t].wind_dir_deg)
        if t > 0:
            atm.advance(cfg.loop.dt_s)
        phi = atm.piston_free_phase_nm(self.system.science.weight)
        dt = time.perf_counter() - t0
        self.seconds += dt
        self.sky_seconds += dt
        return phi

    def step(self, t: int, controller: Controller, phi: torch.Tensor) -> FrameStep:
        """The frame of the timeline (module docstring) at ``t`` under ``controller``, from the
        atmosphere's OPD ``phi``: the command on the mirror, the residual and its metrics, the
        measurement and the controller's next command (queued). Nothing is recorded: that is
        :meth:`frame`'s, and the differentiable rollout calls this with autograd on."""
        system, sc = self.system, self.system.science
        D = system.calibration.interaction_matrix
        phi = phi.to(self.dtype)
        # s* feeds only the zero-latency references and the record: skip it otherwise
        c_star = s_star = None
        if self.delay == 0 or t in self.rec_pos:
            c_star = system.best_fit_command(phi)
            s_star = matmul_right(c_star, D.T)
        obs = s_pol = s_res = None
        if self.delay == 0:
            obs = Observation(t, None, None, self.zero_cmd, s_star, c_star)
            c = controller.step(obs)
        else:
            c = self.queue.popleft()
        resid, rms, ol_rms, var_t, strehl_frame = sc.residual(phi, system.dm.surface_nm(c))
        if self.delay > 0 or t in self.rec_pos:
            # a zero-latency reference (oracle, DM best fit) never sees the WFS: its slopes are
            # only measured for the record. Skipping them changes nothing else: the photon
            # noise of (simulation, frame) is drawn from its own key, not from a stream
            s_res = system.wfs.measure(resid, self.photons, self.seeds, t, noise=self.noise)
            s_pol = s_res + matmul_right(c, D.T)
        if self.delay > 0:
            obs = Observation(t, s_pol, s_res, c, s_star)
            self.queue.append(controller.step(obs))
        return FrameStep(obs, c, resid, rms, ol_rms, var_t, strehl_frame, s_pol, s_res, s_star)

    def frame(self, t: int, controller: Controller, phi: torch.Tensor | None = None) -> Observation | None:
        """Frame ``t`` under ``controller`` (:meth:`step`) and its record: the per-frame
        metrics, the recorded slopes, and after burn-in the long-exposure PSF, variance and PSD.
        Returns what the controller was shown. ``phi``: the atmosphere's OPD at ``t``
        (:meth:`phase`), from this state's own atmosphere when None."""
        if phi is None:
            phi = self.phase(t)
        t0 = time.perf_counter()
        f = self.step(t, controller, phi)
        rms, ol_rms, cmd_rms, cmd_max, strehl_frame = self.per_frame.unbind(0)
        rms[:, t], ol_rms[:, t], strehl_frame[:, t] = f.rms_nm, f.open_loop_rms_nm, f.strehl_frame
        cmd_rms[:, t] = f.command.pow(2).mean(-1).sqrt()
        cmd_max[:, t] = f.command.abs().amax(-1)
        if t in self.rec_pos:
            i = self.rec_pos[t]
            self.pol_rec[:, i], self.res_rec[:, i], self.fit_rec[:, i] = f.s_pol.cpu(), f.s_res.cpu(), f.s_star.cpu()
        if t >= self.burn_in:
            # the PSF core (a matrix Fourier transform) only where it is averaged
            psf = self.system.science.psf_core(f.residual)
            self.psf_sum = psf if self.psf_sum is None else self.psf_sum + psf
            self.var_sum += f.phase_var_rad2.double()
            if self.psd_acc is not None:
                self.psd_acc.add(f.residual)
        self.seconds += time.perf_counter() - t0
        return f.observation

    def finish(self, controller_name: str) -> xr.Dataset:
        per_frame = self.per_frame.cpu()
        rms, ol_rms, cmd_rms, cmd_max, strehl_frame = per_frame.unbind(0)
        n_acc = self.steps - self.burn_in
        psf_long = (self.psf_sum / n_acc).cpu()
        strehl = psf_long.amax(dim=(-2, -1))
        marechal = torch.exp(-(self.var_sum / n_acc)).float().cpu()
        return self.system._dataset(self.params, controller_name, self.record, self.pol_rec, self.res_rec,
                                    self.fit_rec, rms, ol_rms, cmd_rms, cmd_max, strehl_frame, psf_long, strehl,
                                    marechal, self.photons.cpu(), self.burn_in, self.seconds, self.psd_acc,
                                    self.delay)
