"""The shared warm-up (issue 12: the medium figures in an hour). Every run of a paired
experiment is the same POL-integrator loop until the switch frame, so ``run_paired``
simulates those frames once per batch and forks the loop there (``AOSystem.run_forked``);
every run sees the same atmosphere, so its phase is computed once per frame for all of them.
It is an optimisation only: the results must be those of one full run per controller, bit
for bit, so every comparison here is exact equality."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.adaptive_linear import AdaptiveLinearController
from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.learned import DenseController, LSTMController
from aocompanion.control.linear import LinearPredictor, modal_basis, system_phase_metric
from aocompanion.control.reference import Oracle
from aocompanion.control.watchdog import Watchdog
from aocompanion.models import ConvLSTMPredictor, DenseCNN
from aocompanion.models.convlstm import LSTMConfig
from aocompanion.models.dense import DenseConfig
from aocompanion.sim.loop import WindChange
from aocompanion.sim.params import SimParams
from aocompanion.sim.switch import Switched

# the loop's own timing, the only thing that may differ between the two paths
TIMING_ATTRS = ("seconds", "frames_per_s", "controller")


def _networks(gemini):
    torch.manual_seed(0)
    dense = DenseCNN(DenseConfig(width=8, blocks=2, layers=2, history=5), mask=gemini.wfs.valid)
    torch.nn.init.normal_(dense.head.weight, std=0.02)
    lstm = ConvLSTMPredictor(LSTMConfig(encoder=8, history=5), mask=gemini.wfs.valid)
    return dense, lstm


def _factories(gemini):
    """Controllers of every kind a figure runs: an integrator of another gain, a dense CNN
    (stateless beyond its history: ``observe``), a ConvLSTM (state carried: it must step), and
    a recursive least-squares predictor under the watchdog (state, and a supervisor)."""
    dense, lstm = _networks(gemini)
    basis = modal_basis(gemini.context.command_matrix, system_phase_metric(gemini))
    w = torch.zeros(basis.shape[1], 6)
    w[:, -1] = 1.0
    persistence = LinearPredictor(basis, w, history=6, lead=2)

    def adaptive(p):
        wd = Watchdog(AdaptiveLinearController(persistence, forgetting=0.95, prior_frames=5.0, learn_after=8))
        wd.name = "adaptive"
        return wd

    return {
        "integrator": lambda p: POLIntegrator(0.35),
        "gain-0.5": lambda p: POLIntegrator(0.5),
        "dense": lambda p: DenseController(dense, 0.2),
        "lstm": lambda p: LSTMController(lstm, 0.2),
        "adaptive": adaptive,
        "oracle": lambda p: Oracle(),
    }


def _params(gemini, batch=3):
    return SimParams.from_config(gemini.cfg, batch=batch, seed=41, magnitude=torch.linspace(8, 16, batch),
                                 r0_m=torch.linspace(0.12, 0.18, batch))


def _assert_same(a, b, what):
    assert set(a.data_vars) == set(b.data_vars), what
    for v in a.data_vars:
        assert np.array_equal(a[v].values, b[v].values, equal_nan=True), (what, v)
    for k in set(a.attrs) - set(TIMING_ATTRS):
        assert a.attrs[k] == b.attrs[k], (what, k)


def test_run_forked_equals_a_switched_run_per_controller(gemini):
    """Everything the loop records (slopes at every frame, per-frame metrics, PSF, PSD) under
    a wind change before and one after the switch."""
    p = _params(gemini)
    changes = [WindChange(f, torch.full((3, 3), s, dtype=torch.float64), torch.full((3, 3), d, dtype=torch.float64))
               for f, s, d in ((7, 12.0, 30.0), (20, 30.0, 200.0))]
    kw = dict(steps=30, burn_in=12, psd=True, wind_changes=changes)
    names = ["gain-0.5", "dense", "lstm", "adaptive"]
    f = _factories(gemini)
    # the references run from frame 0 on the same atmosphere: the oracle (zero latency, its
    # slopes measured only for the record) and an integrator of the loop's delay
    refs = [Oracle(), POLIntegrator(0.2)]
    forked = list(gemini.run_forked(p, POLIntegrator(0.35), [f[n](p) for n in names], switch_frame=15,
                                    references=refs, **kw))
    assert len(forked) == len(names) + len(refs)
    for name, ds in zip(names, forked):
        ref = gemini.run(p, f[name](p), warmup=POLIntegrator(0.35), switch_frame=15, **kw)
        _assert_same(ds, ref, name)
        assert ds.attrs["controller"] == ref.attrs["controller"]
    for ctrl, ds in zip([Oracle(), POLIntegrator(0.2)], forked[len(names):]):
        ref = gemini.run(p, ctrl, **kw)
        _assert_same(ds, ref, ctrl.name)
        assert ds.attrs["controller"] == ref.attrs["controller"]
    # unrecorded, the oracle's slopes are not measured at all: nothing else changes
    quiet = gemini.run(p, Oracle(), record_frames=[], **kw)
    slopes = ["pol_slopes", "residual_slopes", "best_fit_slopes"]
    _assert_same(quiet.drop_vars(slopes), forked[len(names)].drop_vars(slopes), "oracle, no record")
    # and the controllers act: after the switch the gain-0.5 loop is not the 0.35 one
    base = gemini.run(p, POLIntegrator(0.35), **kw)
    assert np.array_equal(forked[0].pol_slopes.values[:, :15], base.pol_slopes.values[:, :15])
    assert not np.array_equal(forked[0].pol_slopes.values[:, 16:], base.pol_slopes.values[:, 16:])


def test_run_paired_shared_warmup_changes_no_bit(gemini):
    """Two batches (one partial), reference controllers among the switched ones."""
    from aocompanion.paper import experiments as E

    p = _params(gemini, batch=5)
    kw = dict(steps=40, switch_frame=15, batch=3, progress=False)
    shared = E.run_paired(gemini.cfg, p, _factories(gemini), shared_warmup=True, **kw)
    alone = E.run_paired(gemini.cfg, p, _factories(gemini), shared_warmup=False, **kw)
    assert shared.identical(alone)
    assert list(shared.controller.values) == list(_factories(gemini))


def test_a_dense_network_is_not_run_before_the_switch(gemini):
    """Before the switch its commands are thrown away; it is only shown the frames
    (``observe``), and the run is the same bit for bit as one that steps it every frame."""
    dense, _ = _networks(gemini)
    calls = []
    hook = dense.register_forward_hook(lambda *a: calls.append(1))
    p = _params(gemini)
    try:
        fast = gemini.run(p, DenseController(dense, 0.2), warmup=POLIntegrator(0.35), switch_frame=12, steps=30,
                          burn_in=12)
        assert len(calls) == 30 - 12

        class Stepped(DenseController):  # the behaviour before observe existed
            observe = None

        calls.clear()
        slow = gemini.run(p, Stepped(dense, 0.2), warmup=POLIntegrator(0.35), switch_frame=12, steps=30, burn_in=12)
        assert len(calls) == 30
    finally:
        hook.remove()
    _assert_same(fast, slow, "dense")


def test_run_forked_refuses_what_a_switch_refuses(gemini):
    p = _params(gemini)
    with pytest.raises(ValueError, match="same latency"):
        list(gemini.run_forked(p, POLIntegrator(0.35), [Oracle()], switch_frame=5, steps=10, burn_in=5))
    with pytest.raises(ValueError, match="switch_frame"):
        list(gemini.run_forked(p, POLIntegrator(0.35), [POLIntegrator(0.5)], switch_frame=10, steps=10, burn_in=5))
    with pytest.raises(ValueError, match="latency"):
        list(gemini.run_forked(p, Oracle(), [Oracle()], switch_frame=5, steps=10, burn_in=5))
    # Switched's own check, unchanged
    with pytest.raises(ValueError, match="same latency"):
        Switched(POLIntegrator(0.35), Oracle(), 5)
