"""A safety wrapper for learned (or any untrusted) controllers.

Each frame the watchdog steps both the wrapped controller and a fallback POL integrator, so the
integrator's state is always warm (in POL form its state does not depend on who drives the
mirror). Per simulation, batched with ``torch.where`` (no loop over simulations), it hands the
loop to the integrator when

- the wrapped output (command, or predicted slopes) is non-finite — at once; or
- its predicted slopes depart from the POL measurement: RMS over slopes of
  ŝ(t+2) - s(t) > ``k_sigma`` × running RMS of s, for ``k_frames`` consecutive frames.

ŝ is the wrapped controller's ``predicted_slopes`` attribute when it has one of the right shape,
else D u (the slopes its command would remove). A good predictor's ŝ(t+2) - s(t) is measurement
noise plus two frames of evolution: about 0.3 of the POL RMS at mag 8 and 0.7 at mag 16 on the
Gemini preset, well below the default bound of 3. The running RMS is an exponential average of
the mean square of s(t) (time constant ``rms_frames``), updated only on frames that are not
suspect, so a run-away cannot inflate its own bound.

While a simulation is suspect but not yet tripped (``hold_while_suspect``, default on) it already
gets the integrator's command: a suspect output never reaches the mirror, and ``k_frames`` only
debounces the decision to trip for good. On tripping, the integrator is warm-started with the
last command the watchdog handed out for that simulation on a frame that was not suspect
(bumpless transfer: the integrator's recursion continues from the command it replaces, and
with ``hold_while_suspect`` off an exploding output that reached the mirror is not where it
restarts), else it keeps its own warm state. Without hold, a suspect command that went out is on
the mirror ``delay`` frames later, and the POL slopes of that frame are not to be trusted (a
huge command throws the spots off the subapertures' fields, so s_res saturates and
s = s_res + D c no longer measures the atmosphere): the integrator's state is frozen on those
frames instead of integrating them. Once tripped a simulation stays on the integrator,
unless ``rearm_frames`` is set: then after that many consecutive frames with a finite, non-
departing wrapped output it is handed back (event ``"rearmed"``).

Records: ``events`` — list of (sim, frame, reason) with reason ``"non-finite output"``,
``"slope departure"``, ``"controller error"`` or ``"rearmed"``; ``tripped`` — [B, T] bool (frames
0…T-1 as stepped) of which simulations were on the integrator; ``annotate(ds)`` adds both to a
run's dataset.
"""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Controller, Observation

log = logging.getLogger(__name__)

NON_FINITE = "non-finite output"
DEPARTURE = "slope departure"
ERROR = "controller error"
REARMED = "rearmed"


class Watchdog:
    """Wrap ``controller``; fall back to ``fallback`` (default ``POLIntegrator(0.35)``).

    Parameters
    ----------
    controller : the wrapped controller (same latency as the fallback).
    fallback : a POL integrator, or anything with ``reset``, ``step``, ``warm_start(command)``
        and its current command state in ``.u`` [B, n_act] nm.
    k_sigma : departure bound, in units of the running POL slope RMS, in (0, inf).
    k_frames : consecutive departing frames that trip, integer >= 1.
    rms_frames : time constant of the running RMS, frames, >= 1.
    hold_while_suspect : give suspect simulations the integrator's command before they trip.
    rearm_frames : None (stay tripped) or consecutive good frames before handing back, >= 1.
    """

    def __init__(self, controller: Controller, fallback: POLIntegrator | None = None, *, k_sigma: float = 3.0,
                 k_frames: int = 3, rms_frames: float = 200.0, hold_while_suspect: bool = True,
                 rearm_frames: int | None = None) -> None:
        fallback = POLIntegrator(0.35) if fallback is None else fallback
        if not (isinstance(k_sigma, (int, float)) and math.isfinite(k_sigma) and k_sigma > 0):
            raise ValueError(f"k_sigma = {k_sigma!r} is outside the accepted range (0, inf)")
        if not (isinstance(k_frames, int) and k_frames >= 1):
            raise ValueError(f"k_frames = {k_frames!r} must be an integer >= 1")
        if not (isinstance(rms_frames, (int, float)) and math.isfinite(rms_frames) and rms_frames >= 1):
            raise ValueError(f"rms_frames = {rms_frames!r} is outside the accepted range [1, inf)")
        if rearm_frames is not None and not (isinstance(rearm_frames, int) and rearm_frames >= 1):
            raise ValueError(f"rearm_frames = {rearm_frames!r} must be None or an integer >= 1")
        if (controller.latency or None) != (fallback.latency or None):
            raise ValueError(f"the wrapped controller's latency ({controller.latency}) differs from the "
                             f"fallback's ({fallback.latency})")
        for attr in ("warm_start", "step", "reset"):
            if not hasattr(fallback, attr):
                raise ValueError(f"the fallback controller needs a {attr!r} method (a POLIntegrator)")
        self.controller, self.fallback = controller, fallback
        self.k_sigma, self.k_frames, self.rms_frames = float(k_sigma), int(k_frames), float(rms_frames)
        self.hold_while_suspect, self.rearm_frames = bool(hold_while_suspect), rearm_frames
        self.latency = controller.latency
        self.name = f"watchdog({controller.name})"
        self.events: list[tuple[int, int, str]] = []

    # ------------------------------------------------------------------ protocol
    def reset(self, context: ControlContext, batch: int) -> None:
        self.controller.reset(context, batch)
        self.fallback.reset(context, batch)
        dev = context.device
        self.D = context.interaction_matrix
        self.batch = int(batch)
        self.on_fallback = torch.zeros(batch, dtype=torch.bool, device=dev)
        self.streak = torch.zeros(batch, dtype=torch.long, device=dev)  # consecutive departing frames
        self.good = torch.zeros(batch, dtype=torch.long, device=dev)  # consecutive good frames (re-arm)
        self.mean_square: torch.Tensor | None = None  # [B] running mean square of POL slopes
        self.last_command: torch.Tensor | None = None  # [B, n_act] handed out last frame
        self.last_safe: torch.Tensor | None = None  # [B, n_act] last handed out on a non-suspect frame
        self.departure_ratio: torch.Tensor | None = None
        self.delay = context.loop_delay if self.latency is None else int(self.latency)
        # flags of the last `delay` handed-out commands: True where a suspect output went out
        self._suspect_out = [torch.zeros(batch, dtype=torch.bool, device=dev) for _ in range(self.delay)]
        self.events = []
        self._tripped: list[torch.Tensor] = []
        self._frames: list[int] = []

    def _wrapped(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """(command [B, n_act], predicted slopes [B, n_slopes], raised) of the wrapped controller."""
        s = obs.pol_slopes
        try:
            u = self.controller.step(obs)
        except Exception:  # an untrusted model failing must not stop the loop
            log.exception("watchdog: %s raised at frame %d; handing all simulations to the integrator",
                          self.controller.name, obs.frame)
            nan = torch.full((s.shape[0], self.D.shape[1]), float("nan"), device=s.device)
            return nan, torch.full_like(s, float("nan")), True
        pred = getattr(self.controller, "predicted_slopes", None)
        if not isinstance(pred, torch.Tensor) or tuple(pred.shape) != tuple(s.shape):
            pred = matmul_right(torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0), self.D.T)
            pred = torch.where(torch.isfinite(u).all(-1, keepdim=True), pred, torch.full_like(pred, float("nan")))
        return u, pred, False

    def step(self, obs: Observation) -> torch.Tensor:
        s = obs.pol_slopes
        if s is None:
            raise ValueError("the watchdog needs POL slopes (latency must not be 0)")
        t = int(obs.frame)
        B = s.shape[0]
        ms_now = s.pow(2).mean(-1)
        if self.mean_square is None:
            self.mean_square = ms_now.clone()
        # Stop asking a wrapped controller nobody will listen to again.
        needed = self.rearm_frames is not None or not bool(self.on_fallback.all())
        if needed:
            u, pred, raised = self._wrapped(obs)
        else:
            u = pred = None
            raised = False
        if u is not None:
            finite = torch.isfinite(u).all(-1) & torch.isfinite(pred).all(-1)
            dep = (torch.nan_to_num(pred - s, nan=0.0, posinf=0.0, neginf=0.0).pow(2).mean(-1)).sqrt()
            ratio = dep / self.mean_square.sqrt().clamp_min(1e-12)
            departing = finite & (ratio > self.k_sigma)
            self.departure_ratio = torch.where(finite, ratio, torch.full_like(ratio, float("inf")))
        else:
            finite = torch.zeros(B, dtype=torch.bool, device=s.device)
            departing = torch.zeros_like(finite)
        self.streak = torch.where(departing, self.streak + 1, torch.zeros_like(self.streak))
        suspect = (~finite) | departing
        # the bound follows the POL slopes only on frames that are not suspect
        alpha = 1.0 / self.rms_frames
        self.mean_square = torch.where(suspect, self.mean_square, (1 - alpha) * self.mean_square + alpha * ms_now)

        armed = ~self.on_fallback
        trip_nonfinite = armed & ~finite
        trip_departure = armed & finite & (self.streak >= self.k_frames)
        new_trip = trip_nonfinite | trip_departure
        rearm = torch.zeros_like(new_trip)
        if self.rearm_frames is not None and u is not None:
            self.good = torch.where(self.on_fallback & ~suspect, self.good + 1, torch.zeros_like(self.good))
            rearm = self.on_fallback & (self.good >= self.rearm_frames)
            self.good = torch.where(rearm, torch.zeros_like(self.good), self.good)

        # bumpless transfer: the integrator continues from the last command handed out
        if bool(new_trip.any()) and self.last_safe is not None:
            ok = new_trip.unsqueeze(-1) & torch.isfinite(self.last_safe).all(-1, keepdim=True)
            self.fallback.warm_start(torch.where(ok, self.last_safe, self.fallback.u))
        u_prev = self.fallback.u.clone()
        u_fb = self.fallback.step(obs)
        corrupt = self._suspect_out.pop(0) if self.delay > 0 else torch.zeros_like(new_trip)
        if bool(corrupt.any()):
            u_fb = torch.where(corrupt.unsqueeze(-1), u_prev, u_fb)
            self.fallback.warm_start(u_fb)

        self.on_fallback = (self.on_fallback | new_trip) & ~rearm
        use_fb = self.on_fallback | (suspect if self.hold_while_suspect else ~finite)
        out = u_fb if u is None else torch.where(use_fb.unsqueeze(-1), u_fb, u)
        self.last_command = out.clone()
        safe = (use_fb | ~suspect).unsqueeze(-1)
        if self.delay > 0:
            self._suspect_out.append(~safe.squeeze(-1))
        self.last_safe = torch.where(safe, out, u_fb if self.last_safe is None else self.last_safe)
        self._record(t, trip_nonfinite, trip_departure, rearm, raised)
        return out

    # ------------------------------------------------------------------ records
    def _record(self, t, trip_nonfinite, trip_departure, rearm, raised) -> None:
        self._frames.append(t)
        self._tripped.append(self.on_fallback.cpu().clone())
        for mask, reason in ((trip_nonfinite, ERROR if raised else NON_FINITE), (trip_departure, DEPARTURE),
                             (rearm, REARMED)):
            if bool(mask.any()):
                for b in mask.nonzero().squeeze(-1).tolist():
                    self.events.append((int(b), t, reason))
                    log.warning("watchdog: simulation %d, frame %d: %s", b, t, reason)

    @property
    def tripped(self) -> np.ndarray:
        """[B, T] bool: True where the simulation was on the fallback integrator after frame t's
        decision (frames in the order stepped, normally 0 … T-1)."""
        if not self._tripped:
            return np.zeros((getattr(self, "batch", 0), 0), dtype=bool)
        return torch.stack(self._tripped, dim=1).numpy()

    @property
    def frames(self) -> np.ndarray:
        return np.asarray(self._frames, dtype=int)

    def annotate(self, ds):
        """Add ``watchdog_tripped`` (sim, frame) and the events (attribute ``watchdog_events``,
        JSON list of [sim, frame, reason]) to a run's dataset from ``AOSystem.run``."""

        import xarray as xr

        trip = xr.DataArray(np.zeros((ds.sizes["sim"], ds.sizes["frame"]), dtype=bool), dims=("sim", "frame"),
                            coords={"sim": ds.sim, "frame": ds.frame},
                            attrs={"long_name": "simulation handed to the fallback integrator by the watchdog"})
        rec = self.tripped
        if rec.shape[0] != ds.sizes["sim"]:
            raise ValueError(f"the watchdog ran {rec.shape[0]} simulations, the dataset has {ds.sizes['sim']}")
        frames = self.frames
        keep = (frames >= 0) & (frames < ds.sizes["frame"])
        trip.values[:, frames[keep]] = rec[:, keep]
        out = ds.assign(watchdog_tripped=trip)
        out.attrs["watchdog_events"] = json.dumps([[b, f, r] for b, f, r in self.events])
        out.attrs["watchdog"] = json.dumps({"k_sigma": self.k_sigma, "k_frames": self.k_frames,
                                            "rms_frames": self.rms_frames, "fallback": self.fallback.name,
                                            "hold_while_suspect": self.hold_while_suspect,
                                            "rearm_frames": self.rearm_frames})
        return out


def guarded(ctrl):
    """``ctrl`` under the watchdog, as observatories run the linear predictors.
    The watchdog hands a simulation whose output is non-finite or departs from the measurements
    to the integrator, as a real system's supervisor would; it does not catch a slow closed-loop
    instability (hence ``adapt_from_photons`` for the adaptive one). Named as the wrapped
    controller."""
    wd = Watchdog(ctrl)
    wd.name = ctrl.name
    return wd
