"""Watchdog: trips per simulation on non-finite output and on k consecutive slope departures,
holds suspect outputs back, warm-starts the integrator, records events; closed loop with broken
models (NaN from frame 150, output x10 per frame from frame 150)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.watchdog import DEPARTURE, ERROR, NON_FINITE, REARMED, Watchdog
from aocompanion.sim.protocol import ControlContext, Observation


class Broken:
    """Runs ``base`` and breaks its output from ``frame`` on, for the simulations in ``sims``
    (all if None): ``mode`` "nan" (NaN output), "explode" (x10 per frame), "raise", or
    "offset" (adds 2000 nm to every actuator during [frame, until))."""

    latency = None

    def __init__(self, base, mode: str, frame: int, sims=None, until: int | None = None):
        self.base, self.mode, self.frame, self.sims, self.until = base, mode, frame, sims, until
        self.name = f"broken-{mode}({base.name})"

    def reset(self, context, batch):
        self.base.reset(context, batch)
        self.batch = batch

    def step(self, obs):
        u = self.base.step(obs).clone()
        t = obs.frame
        if t < self.frame or (self.until is not None and t >= self.until):
            return u
        if self.mode == "raise":
            raise RuntimeError("model crashed")
        sel = torch.zeros(self.batch, dtype=torch.bool)
        sel[list(range(self.batch)) if self.sims is None else self.sims] = True
        if self.mode == "nan":
            bad = torch.full_like(u, float("nan"))
        elif self.mode == "explode":
            bad = u * 10.0 ** (t - self.frame + 1)
        else:
            bad = u + 2000.0
        return torch.where(sel[:, None], bad, u)


def _context(n_slopes=10, n_act=5):
    g = torch.Generator().manual_seed(0)
    D = torch.randn(n_slopes, n_act, generator=g) * 0.01
    valid = torch.zeros(4, 4, dtype=torch.bool)
    valid.view(-1)[: n_slopes // 2] = True
    return ControlContext(D, torch.linalg.pinv(D), valid, 2, 800.0, torch.device("cpu"))


def _drive(wd, ctx, frames=40, batch=3, seed=1):
    """Feed POL slopes s = D c_atm + noise with a slowly varying c_atm; returns the commands."""
    g = torch.Generator().manual_seed(seed)
    wd.reset(ctx, batch)
    c_atm = torch.randn(batch, ctx.n_actuators, generator=g) * 100
    out = []
    for t in range(frames):
        c_atm = 0.98 * c_atm + 20 * torch.randn(batch, ctx.n_actuators, generator=g)
        s = c_atm @ ctx.interaction_matrix.T + 0.05 * torch.randn(batch, ctx.n_slopes, generator=g)
        out.append(wd.step(Observation(t, s, None, torch.zeros(batch, ctx.n_actuators))))
    return torch.stack(out, 1)


def test_nan_trips_only_that_simulation_at_once_and_integrator_takes_over():
    ctx = _context()
    wd = Watchdog(Broken(POLIntegrator(0.5), "nan", 10, sims=[1]), POLIntegrator(0.35))
    u = _drive(wd, ctx)
    assert torch.isfinite(u).all()
    assert wd.events == [(1, 10, NON_FINITE)]
    trip = wd.tripped
    assert trip.shape == (3, 40)
    assert not trip[[0, 2]].any() and not trip[1, :10].any() and trip[1, 10:].all()
    # sims 0 and 2 got the wrapped (gain 0.5) commands throughout; sim 1 matches neither at frame 10
    ref = _drive(Watchdog(POLIntegrator(0.5), POLIntegrator(0.35)), ctx)
    assert torch.equal(u[[0, 2]], ref[[0, 2]])
    assert torch.equal(u[1, :10], ref[1, :10])


def test_departure_needs_k_consecutive_frames_and_suspect_outputs_are_held():
    ctx = _context()
    # a 2-frame glitch (frames 10, 11) does not trip with k_frames = 3 ...
    wd = Watchdog(Broken(POLIntegrator(0.35), "offset", 10, until=12), POLIntegrator(0.35), k_frames=3)
    u = _drive(wd, ctx)
    assert wd.events == [] and not wd.tripped.any()
    # ... but the glitched commands were held back: the output equals the plain integrator's
    ref = _drive(Watchdog(POLIntegrator(0.35), POLIntegrator(0.35)), ctx)
    assert torch.allclose(u, ref, atol=1e-3)
    # a lasting departure trips on its third frame
    wd = Watchdog(Broken(POLIntegrator(0.35), "offset", 10), POLIntegrator(0.35), k_frames=3)
    _drive(wd, ctx)
    assert wd.events == [(b, 12, DEPARTURE) for b in range(3)]


def test_rearm_exception_and_explosion_without_hold():
    ctx = _context()
    wd = Watchdog(Broken(POLIntegrator(0.35), "offset", 10, until=15), POLIntegrator(0.35), k_frames=2,
                  rearm_frames=5)
    _drive(wd, ctx, batch=1)
    assert wd.events == [(0, 11, DEPARTURE), (0, 19, REARMED)]
    assert wd.tripped[0, 11:19].all() and not wd.tripped[0, 19:].any()

    wd = Watchdog(Broken(POLIntegrator(0.35), "raise", 5), POLIntegrator(0.35))
    u = _drive(wd, ctx, batch=2)
    assert torch.isfinite(u).all() and wd.events == [(0, 5, ERROR), (1, 5, ERROR)]

    # without hold, two exploded commands (x10, x100) go out; the integrator restarts from the
    # last command before the explosion (frame 9), not from the exploded one, and holds it on
    # frames 12 and 13, whose POL slopes were measured with the exploded commands on the mirror
    wd = Watchdog(Broken(POLIntegrator(0.35), "explode", 10), POLIntegrator(0.35), k_frames=3,
                  hold_while_suspect=False)
    u = _drive(wd, ctx, batch=1)
    assert wd.events == [(0, 12, DEPARTURE)]
    ref = _drive(Watchdog(POLIntegrator(0.35), POLIntegrator(0.35)), ctx, batch=1)
    assert float(u[0, 10].norm()) > 5 * float(ref[0, 10].norm())
    assert torch.equal(u[0, 12], u[0, 9]) and torch.equal(u[0, 13], u[0, 9])
    assert float((u[0, 25:] - ref[0, 25:]).abs().max()) < 0.05 * float(ref[0, 25:].abs().max())


def test_parameter_validation():
    for kw, name in (({"k_sigma": 0}, "k_sigma"), ({"k_frames": 0}, "k_frames"),
                     ({"rms_frames": 0.5}, "rms_frames"), ({"rearm_frames": 0}, "rearm_frames")):
        with pytest.raises(ValueError, match=name):
            Watchdog(POLIntegrator(), **kw)


@pytest.mark.slow
def test_broken_models_in_closed_loop(gemini):
    """Mags 8, 8, 16, 16; 300 frames, switch at frame 100, failure from frame 150. The wrapped
    'model' is a gain-0.5 POL integrator (not the fallback), so its commands differ from the
    fallback's until the watchdog takes over; without hold the exploded commands (x10, x100)
    reach the mirror for two frames."""
    from aocompanion.sim.params import SimParams

    p = SimParams.from_config(gemini.cfg, batch=4, seed=300, magnitude=torch.tensor([8.0, 8.0, 16.0, 16.0]))
    kw = dict(steps=300, burn_in=100, record_frames=[], warmup=POLIntegrator(0.35), switch_frame=100)
    ref = gemini.run(p, POLIntegrator(0.35), steps=300, burn_in=100, record_frames=[])
    print(f"integrator K Strehl {np.round(ref.strehl_k.values, 3)} "
          f"(photons/subap/frame {np.round(ref.photons_per_subap.values, 3)})")
    for mode, frame, reason, hold in (("nan", 150, NON_FINITE, True), ("explode", 152, DEPARTURE, True),
                                      ("explode", 152, DEPARTURE, False)):
        wd = Watchdog(Broken(POLIntegrator(0.5), mode, 150), POLIntegrator(0.35), hold_while_suspect=hold)
        ds = wd.annotate(gemini.run(p, wd, **kw))
        s = ds.strehl_k.values
        print(f"{mode} (hold {hold}): K Strehl {np.round(s, 3)}, max |command| after frame 150 "
              f"{ds.command_max_nm.values[:, 150:].max():.3g} nm, events {wd.events}")
        for v in ("strehl_k", "rms_nm", "command_max_nm"):
            assert np.isfinite(ds[v].values).all(), v
        assert np.abs(s - ref.strehl_k.values).max() < 0.05
        assert wd.events == [(b, frame, reason) for b in range(4)]
        trip = ds.watchdog_tripped.values
        assert trip.shape == (4, 300) and trip[:, frame:].all() and not trip[:, :frame].any()
        assert json.loads(ds.attrs["watchdog_events"]) == [[b, frame, reason] for b in range(4)]
