"""Every controller kind closes the Gemini loop batch-invariantly: a simulation run alone, in a
batch of 3 and in a batch of 13 gives the same record, at one thread (and at two for the kinds
whose matrix products differ).

Bit for bit for every controller built from the simulator's own products (``aocompanion.
batching``: one aligned GEMM per simulation, whatever the CPU). The learned controllers' network
runs in oneDNN, which picks other convolution kernels for other batch sizes, so there the
guarantee is the stated 1e-5 relative (``tests/control/test_learned.py``), with photon noise
off: a last-bit change would otherwise flip single photons, which the comparison could not tell
from a real batch dependence.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.adaptive_linear import AdaptiveLinearController
from aocompanion.control.gain_scan import OptimisedIntegrator
from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.linear import LinearPredictiveController, LinearPredictor, modal_basis, system_phase_metric
from aocompanion.control.noise_aware_linear import NoiseAwareController, NoiseAwareLinearPredictor
from aocompanion.control.reference import DMBestFit, LaggedOracle, OpenLoop, Oracle
from aocompanion.control.spatiotemporal_linear import SpatioTemporalController, SpatioTemporalPredictor
from aocompanion.sim.params import SimParams

BATCH = 13
ALONE = (0, 6, 12)  # the first, a middle and the last simulation of the batch of 13
STEPS, BURN_IN = 30, 5
RECORDED = ("pol_slopes", "rms_nm", "strehl_k", "command_rms_nm")


@pytest.fixture
def threads(request):
    n = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def modal(gemini):
    """A 'modal' predictor on the system's basis (218 modes: the shape that broke batch
    invariance on an AVX2 EPYC), taps mostly on the newest frame."""
    basis = modal_basis(gemini.context.command_matrix, system_phase_metric(gemini))
    w = torch.zeros(basis.shape[1], 20)
    w[:, -1], w[:, -2] = 0.8, 0.2
    return LinearPredictor(basis, w, history=20, lead=2)


def _spatiotemporal(gemini):
    w = torch.zeros(2 * 20 * 9, 2)
    w[38 * 9 + 4, 0] = w[39 * 9 + 4, 1] = 0.9  # the newest frame's own x and y slopes
    w[38 * 9 + 1, 0] = w[39 * 9 + 7, 1] = 0.05  # and a neighbour's
    return SpatioTemporalController(SpatioTemporalPredictor(w, gemini.context.valid_subapertures))


# kind -> factory(gemini, modal predictor, params of the run) -> a fresh controller
KINDS = {
    "integrator": lambda g, m, p: POLIntegrator(),
    "optimised-integrator": lambda g, m, p: OptimisedIntegrator({8.0: 0.5, 12.0: 0.35, 16.0: 0.2}, p.magnitude),
    "linear": lambda g, m, p: LinearPredictiveController(m),
    "adaptive": lambda g, m, p: AdaptiveLinearController(m, forgetting=0.99, prior_frames=20.0),
    "noise-aware": lambda g, m, p: NoiseAwareController(
        NoiseAwareLinearPredictor((8.0, 12.0, 16.0), [m, LinearPredictor(m.basis, 0.5 * m.weights)]), p.magnitude),
    "spatiotemporal": lambda g, m, p: _spatiotemporal(g),
    "oracle": lambda g, m, p: Oracle(),
    "lagged-oracle": lambda g, m, p: LaggedOracle(),
    "dm-best-fit": lambda g, m, p: DMBestFit(),
    "open-loop": lambda g, m, p: OpenLoop(),
}


def _params(gemini):
    return SimParams.from_config(gemini.cfg, batch=BATCH, seed=21, magnitude=torch.linspace(8, 16, BATCH),
                                 r0_m=torch.linspace(0.12, 0.2, BATCH))


# at two threads, the kinds whose matrix products differ (the others reuse these products):
# the loop's own, the 218-mode basis, the neighbourhood filter, the best fit
TWO_THREADS = ("integrator", "adaptive", "spatiotemporal", "oracle")


@pytest.mark.parametrize("kind,threads", [(k, 1) for k in KINDS] + [(k, 2) for k in TWO_THREADS],
                         ids=[f"{k}-1-thread" for k in KINDS] + [f"{k}-2-threads" for k in TWO_THREADS],
                         indirect=["threads"])
def test_controller_alone_in_3_and_in_13_is_bit_identical(gemini, modal, threads, kind):
    make = KINDS[kind]
    p13 = _params(gemini)

    def run(p):
        return gemini.run(p, make(gemini, modal, p), steps=STEPS, burn_in=BURN_IN, record_frames=[0, 10, 29])

    together = run(p13)
    three = run(p13.select([0, 1, 2]))
    for i in range(3):
        for v in RECORDED:
            assert np.array_equal(three[v].values[i], together[v].values[i]), (kind, "batch 3", i, v)
    for i in ALONE:
        alone = run(p13.select([i]))
        for v in RECORDED:
            assert np.array_equal(alone[v].values[0], together[v].values[i]), (kind, "alone", i, v)


@pytest.mark.parametrize("kind", ["dense", "lstm", "lstm-stateful"])
def test_learned_controller_alone_in_3_and_in_13_within_1e5(gemini, kind):
    from aocompanion.control.learned import DenseController, LSTMController
    from aocompanion.models import ConvLSTMPredictor, DenseCNN
    from aocompanion.models.convlstm import LSTMConfig
    from aocompanion.models.dense import DenseConfig

    torch.manual_seed(0)
    mask = gemini.wfs.valid
    net = (DenseCNN(DenseConfig(width=8, blocks=2, layers=2, history=5), mask=mask) if kind == "dense"
           else ConvLSTMPredictor(LSTMConfig(encoder=8, history=5), mask=mask))
    torch.nn.init.normal_(net.head.weight, std=0.02)
    cls = DenseController if kind == "dense" else \
        (lambda m, scale: LSTMController(m, scale, memory="stateful" if kind == "lstm-stateful" else "window"))
    p13 = _params(gemini)
    kw = dict(steps=STEPS, burn_in=BURN_IN, warmup=POLIntegrator(), switch_frame=10, noise=False)

    together = gemini.run(p13, cls(net, 0.2), **kw)
    three = gemini.run(p13.select([0, 1, 2]), cls(net, 0.2), **kw)
    for i in range(3):
        for v in ("pol_slopes", "rms_nm", "strehl_k"):
            np.testing.assert_allclose(three[v].values[i], together[v].values[i], rtol=1e-5, atol=1e-6,
                                       err_msg=f"{kind} batch 3 sim {i} {v}")
    for i in ALONE:
        alone = gemini.run(p13.select([i]), cls(net, 0.2), **kw)
        for v in ("pol_slopes", "rms_nm", "strehl_k"):
            np.testing.assert_allclose(alone[v].values[0], together[v].values[i], rtol=1e-5, atol=1e-6,
                                       err_msg=f"{kind} alone sim {i} {v}")
