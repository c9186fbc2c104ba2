"""The noise-aware (per flux bin) linear predictor of issue 13."""

from __future__ import annotations

import pytest
import torch

from aocompanion.control.linear import LinearPredictiveController, LinearPredictor, modal_basis, system_phase_metric
from aocompanion.control.noise_aware_linear import NoiseAwareController, NoiseAwareLinearPredictor, fit_noise_aware
from aocompanion.sim.config import preset
from aocompanion.sim.params import SimParams


@pytest.fixture(scope="module")
def two_bins(gemini):
    """Bin [8, 12): persistence (the newest frame); bin [12, 16]: half of it."""
    basis = modal_basis(gemini.context.command_matrix, system_phase_metric(gemini))
    w = torch.zeros(basis.shape[1], 20)
    w[:, -1] = 1.0
    return (NoiseAwareLinearPredictor((8.0, 12.0, 16.0), [LinearPredictor(basis, w), LinearPredictor(basis, 0.5 * w)]),
            LinearPredictor(basis, w))


def test_each_simulation_gets_its_bins_filters_and_equals_the_pooled_controller_there(gemini, two_bins):
    """A simulation in the persistence bin runs bit for bit as the pooled persistence
    controller; one in the other bin predicts half as much (the nearest bin outside the edges)."""
    na, pooled = two_bins
    params = SimParams.from_config(preset("gemini"), batch=3, seed=2, magnitude=torch.tensor([9.0, 13.0, 20.0]))
    assert na.bin_of(params.magnitude).tolist() == [0, 1, 1]
    ctrl = NoiseAwareController(na, params.magnitude)
    ref = LinearPredictiveController(pooled)
    a = gemini.run(params, ctrl, steps=30, burn_in=5, record_frames=[])
    b = gemini.run(params.select([0]), ref, steps=30, burn_in=5, record_frames=[])
    assert torch.equal(torch.as_tensor(a.rms_nm.values[0]), torch.as_tensor(b.rms_nm.values[0]))
    ctrl2 = NoiseAwareController(na, params.magnitude)
    ctrl2.reset(gemini.context, 3)
    ref.reset(gemini.context, 3)
    from aocompanion.sim.protocol import Observation

    s = torch.randn(3, gemini.n_slopes) * 0.05
    obs = Observation(0, s, s, torch.zeros(3, gemini.dm.n_act))
    ctrl2.step(obs), ref.step(obs)
    torch.testing.assert_close(ctrl2.predicted_slopes[1:], 0.5 * ref.predicted_slopes[1:], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(ctrl2.predicted_slopes[0], ref.predicted_slopes[0])


def test_save_load_and_damage(tmp_path, two_bins):
    na, _ = two_bins
    path = tmp_path / "na.pt"
    na.save(path)
    back = NoiseAwareLinearPredictor.load(path)
    assert back.edges == na.edges and torch.equal(back.weights, na.weights)
    raw = bytearray(path.read_bytes())
    i = raw.find(na.weights[1].contiguous().numpy().tobytes()[-64:])
    raw[i:i + 8] = b"\x11" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        NoiseAwareLinearPredictor.load(path)


def test_fit_per_bin_on_a_campaign(campaign, gemini):
    """On the session's random-walk campaign (20 simulations, magnitudes U(8, 16)): one fit per
    bin, each on that bin's samples only, and an empty bin is a clear error."""
    from aocompanion.data.samples import TrainingSamples

    # a large validation share, so that both bins of 20 simulations have validation samples
    train = TrainingSamples(campaign["store"], split="train", split_fractions=(0.6, 0.4, 0.0))
    val = TrainingSamples(campaign["store"], split="val", split_fractions=(0.6, 0.4, 0.0))
    na = fit_noise_aware(train, val, gemini.context, phase=system_phase_metric(gemini), edges=(8.0, 12.0, 16.0))
    n = [p.fit_report["n_train"] for p in na.predictors]
    assert all(k > 0 for k in n) and sum(n) == len(train)
    assert not torch.equal(na.weights[0], na.weights[1])
    with pytest.raises(ValueError, match="bin"):
        fit_noise_aware(train, val, gemini.context, edges=(8.0, 8.001, 16.0))
