"""Linear MMSE predictor: the ridge fit on known processes, persistence, batching, save/load,
and (slow) simulator data: validation error below persistence and closed-loop Strehl above the
paper-gain integrator at mag 16."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.linear import (
    LinearPredictiveController,
    LinearPredictor,
    evaluate_predictor,
    fit_from_runs,
    fit_linear_predictor,
    modal_basis,
    pairs_from_runs,
    persistence_error,
    phase_metric,
    system_phase_metric,
)
from aocompanion.sim.protocol import ControlContext, Observation


def _fake_context(n_slopes=12, n_act=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    D = torch.randn(n_slopes, n_act, generator=g)
    M = torch.linalg.pinv(D)
    valid = torch.zeros(4, 4, dtype=torch.bool)
    valid.view(-1)[: n_slopes // 2] = True
    return ControlContext(D, M, valid, 2, 800.0, torch.device("cpu"))


def _ar_data(n, H=5, n_slopes=12, noise=1.0, seed=1):
    """Independent AR(1) slopes (coefficient 0.9) seen through white noise; target: the clean
    value two frames after the last input."""
    g = torch.Generator().manual_seed(seed)
    T = n + H + 2
    clean = torch.zeros(T, n_slopes, dtype=torch.float64)
    for t in range(1, T):
        clean[t] = 0.9 * clean[t - 1] + torch.randn(n_slopes, generator=g, dtype=torch.float64)
    meas = clean + noise * torch.randn(T, n_slopes, generator=g, dtype=torch.float64)
    x = torch.stack([meas[t:t + H] for t in range(n)])
    y = torch.stack([clean[t + H + 1] for t in range(n)])
    return x.float(), y.float()


def test_fit_beats_persistence_and_picks_lambda_on_validation():
    x, y = _ar_data(3000)
    xv, yv = _ar_data(1000, seed=2)
    p = fit_linear_predictor(x, y, [1e-4, 1e-2, 1.0, 100.0], xv, yv)
    r = p.fit_report
    assert len(r["val_l1"]) == len(r["val_l2"]) == 4
    assert r["ridge"] == r["lambdas"][int(np.argmin(r["val_l2"]))]
    assert r["val_l2"][-1] > min(r["val_l2"])  # a huge ridge shrinks towards zero and loses
    assert min(r["val_l2"]) < 0.8 * r["persistence_val_l2"]
    assert persistence_error(xv, yv)["l2"] == pytest.approx(r["persistence_val_l2"])
    # the lead-2 MMSE of an AR(1) weights the newest frame most and sums to about 0.9^2
    w = p.weights[0]
    assert int(w.argmax()) == w.numel() - 1
    assert float(w.sum()) == pytest.approx(0.81, abs=0.1)


def test_full_structure_fits_cross_slope_dependence():
    """A target that is another slope's past value: only the 'full' map can see it."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2000, 3, 4, generator=g)
    y = torch.zeros(2000, 4)
    y[:, 0] = x[:, -1, 1]
    xv = torch.randn(500, 3, 4, generator=g)
    yv = torch.zeros(500, 4)
    yv[:, 0] = xv[:, -1, 1]
    full = fit_linear_predictor(x, y, [1e-6], xv, yv, structure="full")
    modal = fit_linear_predictor(x, y, [1e-6], xv, yv, structure="modal")
    assert full.fit_report["val_l2"][0] < 1e-6
    assert modal.fit_report["val_l2"][0] > 0.1


def test_modal_basis_spans_command_row_space_and_is_phase_orthogonal():
    ctx = _fake_context()
    M = ctx.command_matrix
    g = torch.Generator().manual_seed(4)
    F = torch.randn(50, M.shape[0], generator=g).abs()
    Q = phase_metric(F, torch.ones(50))
    for B in (modal_basis(M), modal_basis(M, Q)):
        assert torch.allclose(B.T @ B, torch.eye(B.shape[1], dtype=B.dtype), atol=1e-10)
        assert torch.allclose(M.double() @ B @ B.T, M.double(), atol=1e-5)
    B = modal_basis(M, Q)
    G = B.T @ M.double().T @ Q @ M.double() @ B
    assert torch.allclose(G - torch.diag(G.diagonal()), torch.zeros_like(G), atol=1e-8 * float(G.abs().max()))


def test_validation_errors_name_the_parameter():
    x, y = _ar_data(50)
    with pytest.raises(ValueError, match="lambdas"):
        fit_linear_predictor(x, y, [-1.0])
    with pytest.raises(ValueError, match="structure"):
        fit_linear_predictor(x, y, [1.0], structure="deep")
    with pytest.raises(ValueError, match="val_inputs"):
        fit_linear_predictor(x, y, [1.0], x, None)
    with pytest.raises(ValueError, match="targets"):
        fit_linear_predictor(x, y[:, :3], [1.0])
    with pytest.raises(ValueError, match="finite"):
        fit_linear_predictor(x * float("nan"), y, [1.0])


def test_controller_pads_batches_independently_and_round_trips(tmp_path):
    ctx = _fake_context()
    B = modal_basis(ctx.command_matrix)
    g = torch.Generator().manual_seed(5)
    p = LinearPredictor(B, torch.randn(B.shape[1], 4, generator=g), history=4)
    path = tmp_path / "lin.pt"
    p.save(path)
    q = LinearPredictor.load(path)
    assert torch.equal(q.weights, p.weights) and torch.equal(q.basis, p.basis) and q.history == 4
    slopes = torch.randn(6, 3, ctx.n_slopes, generator=g)  # 6 frames, 3 simulations
    outs = {}
    for name, sims in (("batch", [0, 1, 2]), ("alone", [1])):
        c = LinearPredictiveController(q)
        c.reset(ctx, len(sims))
        outs[name] = [c.step(Observation(t, slopes[t, sims], None, torch.zeros(len(sims), 6))) for t in range(6)]
    for a, b in zip(outs["batch"], outs["alone"]):
        assert torch.equal(a[1:2], b)  # a simulation alone equals itself in a batch, bit for bit
    # first call: the history is the first frame repeated
    first = q.predict(slopes[0, :1].unsqueeze(1).expand(1, 4, -1))
    c = LinearPredictiveController(q)
    c.reset(ctx, 1)
    u0 = c.step(Observation(0, slopes[0, :1], None, torch.zeros(1, 6)))
    assert torch.allclose(c.predicted_slopes, first, atol=1e-6)
    assert torch.allclose(u0, first @ ctx.command_matrix.T, atol=1e-4)
    with pytest.raises(ValueError, match="slopes"):
        LinearPredictiveController(q).reset(_fake_context(n_slopes=14, n_act=6), 1)


def test_a_damaged_linear_predictor_is_refused(tmp_path):
    from aocompanion.control.linear import LinearPredictor

    basis = torch.linalg.qr(torch.randn(12, 12, dtype=torch.float64))[0][:, :4]
    lp = LinearPredictor(basis, torch.randn(4, 3, dtype=torch.float64), history=3, lead=2)
    path = tmp_path / "linear.pt"
    lp.save(path)
    assert torch.equal(LinearPredictor.load(path).weights, lp.weights)
    raw = bytearray(path.read_bytes())
    i = raw.find(lp.weights.contiguous().numpy().tobytes()[:16])
    raw[i:i + 8] = b"\x7f" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        LinearPredictor.load(path)


@pytest.mark.slow
def test_linear_predictor_on_simulator_beats_persistence_and_integrator_at_mag16(gemini):
    """Train on 16 POL-integrator runs (mags 8 and 16, 300 frames; 4 of them the validation
    split), then close the loop at mag 16 on other seeds, switching at frame 100."""
    from aocompanion.control.integrator import POLIntegrator
    from aocompanion.sim.params import SimParams

    cfg = gemini.cfg
    mags = torch.tensor([8.0, 16.0] * 8)
    train = gemini.run(SimParams.from_config(cfg, batch=16, seed=2000, magnitude=mags), POLIntegrator(0.35),
                       steps=300, burn_in=100)
    p = fit_from_runs([train], command_matrix=gemini.context.command_matrix, phase=system_phase_metric(gemini),
                      lambdas=[1e-3, 1e-2, 1e-1, 1.0], start_frame=20, val_fraction=0.25)
    r = p.fit_report
    best = min(r["val_l2"])
    print(f"val L2 per lambda {dict(zip(r['lambdas'], np.round(r['val_l2'], 6)))}, L1 "
          f"{np.round(r['val_l1'], 5)}; persistence L2 {r['persistence_val_l2']:.6f}, L1 {r['persistence_val_l1']:.5f}")
    assert best < r["persistence_val_l2"] and min(r["val_l1"]) < r["persistence_val_l1"]
    # per magnitude, on the validation simulations (every 4th, evenly spaced: both magnitudes)
    val_idx = np.unique(np.round(np.linspace(0, 15, 4)).astype(int))
    for m in (8.0, 16.0):
        sims = [int(i) for i in val_idx if float(mags[i]) == m]
        xv, yv = pairs_from_runs([train.isel(sim=sims)], start_frame=100)
        e, e0 = evaluate_predictor(p, xv, yv), persistence_error(xv, yv)
        print(f"mag {m:g} ({float(train.photons_per_subap[sims[0]]):.3g} photons/subap/frame): linear L2 "
              f"{e['l2']:.6f} L1 {e['l1']:.5f}, persistence L2 {e0['l2']:.6f} L1 {e0['l1']:.5f}")
        assert e["l2"] < e0["l2"]

    test = SimParams.from_config(cfg, batch=4, seed=7100, magnitude=16.0)
    ref = gemini.run(test, POLIntegrator(0.35), steps=300, burn_in=100, record_frames=[])
    lin = gemini.run(test, LinearPredictiveController(p), steps=300, burn_in=100, record_frames=[],
                     warmup=POLIntegrator(0.35), switch_frame=100)
    s_ref, s_lin = ref.strehl_k.values, lin.strehl_k.values
    print(f"mag 16 ({float(ref.photons_per_subap[0]):.3g} photons/subap/frame) K Strehl: integrator g=0.35 "
          f"{np.round(s_ref, 3)} mean {s_ref.mean():.3f}; linear {np.round(s_lin, 3)} mean {s_lin.mean():.3f}")
    assert np.isfinite(s_lin).all()
    assert s_lin.mean() > s_ref.mean()


def test_fit_from_samples_reads_normalised_maps():
    """A TrainingSamples-like dataset (maps [2H, n, n] / scale, target [2, n, n] / scale) gives
    the same predictor as the slope tensors it was made from."""
    from aocompanion.control.linear import fit_from_samples

    ctx = _fake_context()
    x, y = _ar_data(600)
    xv, yv = _ar_data(200, seed=2)

    class Maps(torch.utils.data.Dataset):
        scale_arcsec, lead = 2.5, 2

        def __init__(self, x, y):
            self.x = ctx.slopes_to_maps(x).reshape(x.shape[0], -1, 4, 4) / self.scale_arcsec
            self.y = ctx.slopes_to_maps(y) / self.scale_arcsec

        def __len__(self):
            return self.x.shape[0]

        def __getitem__(self, i):
            return self.x[i], self.y[i]

    a = fit_from_samples(Maps(x, y), Maps(xv, yv), ctx, phase=torch.eye(ctx.n_actuators), lambdas=[1e-3, 1e-1],
                         batch_size=128)
    b = fit_linear_predictor(x, y, [1e-3, 1e-1], xv, yv, command_matrix=ctx.command_matrix,
                             phase=torch.eye(ctx.n_actuators))
    assert a.ridge == b.ridge and a.history == 5
    assert torch.allclose(a.weights, b.weights, atol=1e-4)


def test_every_linear_predictor_file_kind_is_declared_once(tmp_path):
    """The three fitted linear predictors share one file base: each declares its format, kind
    and file name once, and the shipped-weights registry reads that declaration."""
    from aocompanion.control import noise_aware_linear, spatiotemporal_linear
    from aocompanion.control.linear import LinearPredictor, PredictorFile
    from aocompanion.zoo.shipped import LINEAR_FORMATS

    classes = (LinearPredictor, noise_aware_linear.NoiseAwareLinearPredictor, spatiotemporal_linear.SpatioTemporalPredictor)
    assert set(PredictorFile.formats.values()) == set(classes)
    assert {LINEAR_FORMATS[c.FORMAT] for c in classes} == {(c.KIND, c, c.FILE) for c in classes}
    # a file of one kind is refused by another's loader, naming what it is not
    pred = LinearPredictor(torch.eye(4)[:, :2], torch.ones(2, 3), history=3)
    pred.save(tmp_path / "p.pt")
    with pytest.raises(ValueError, match="noise-aware linear predictor"):
        noise_aware_linear.NoiseAwareLinearPredictor.load(tmp_path / "p.pt")
    assert torch.equal(LinearPredictor.load(tmp_path / "p.pt").weights, pred.weights)
