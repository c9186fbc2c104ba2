"""The spatio-temporal (shared neighbourhood filter) linear predictor of issue 13."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import Dataset

from aocompanion.control.spatiotemporal_linear import (
    SpatioTemporalController,
    SpatioTemporalPredictor,
    fit_spatiotemporal,
)
from aocompanion.sim.config import preset
from aocompanion.sim.params import SimParams


class ShiftedMaps(Dataset):
    """Random slope maps; the target is the newest frame moved one subaperture to the right
    (zero where the source is off the mask): frozen flow at one subaperture per frame, which a
    radius-1 neighbourhood filter represents exactly."""

    def __init__(self, mask, n=300, history=4, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.mask, self.history, self.lead, self.scale_arcsec = mask, history, 2, 0.5
        x = torch.randn(n, 2 * history, *mask.shape, generator=g) * mask
        src = torch.zeros_like(x[:, -2:])
        src[..., 1:] = x[:, -2:, :, :-1]
        self.x, self.y = x, src * mask

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


def test_the_fit_recovers_a_frozen_flow_shift_exactly(gemini):
    mask = gemini.context.valid_subapertures.cpu()
    train, val = ShiftedMaps(mask, seed=1), ShiftedMaps(mask, n=60, seed=2)
    p = fit_spatiotemporal(train, val, gemini.context, lambdas=(1e-6, 1e-2))
    assert p.fit_report["ridge"] == 1e-6
    x, y = val.x[:8], val.y[:8]
    B, H = 8, val.history
    hist = gemini.context.maps_to_slopes(x.reshape(B, H, 2, *mask.shape)) * val.scale_arcsec
    want = gemini.context.maps_to_slopes(y) * val.scale_arcsec
    torch.testing.assert_close(p.predict(hist), want, rtol=1e-4, atol=1e-5)


def test_batch_invariant_and_persistent(tmp_path, gemini):
    mask = gemini.context.valid_subapertures.cpu()
    w = torch.zeros(2 * 20 * 9, 2)
    # weight 1 on the newest frame's own x and y slopes (centre of the 3x3 neighbourhood)
    w[(2 * 19) * 9 + 4, 0] = 1.0
    w[(2 * 19 + 1) * 9 + 4, 1] = 1.0
    p = SpatioTemporalPredictor(w, mask)
    params = SimParams.from_config(preset("gemini"), batch=3, seed=8, magnitude=12.0)
    together = gemini.run(params, SpatioTemporalController(p), steps=25, burn_in=5, record_frames=[])
    for i in range(3):
        alone = gemini.run(params.select([i]), SpatioTemporalController(p), steps=25, burn_in=5, record_frames=[])
        assert torch.equal(torch.as_tensor(alone.rms_nm.values[0]), torch.as_tensor(together.rms_nm.values[i]))
    path = tmp_path / "st.pt"
    p.save(path)
    assert torch.equal(SpatioTemporalPredictor.load(path).weights, p.weights)
    raw = bytearray(path.read_bytes())
    i = raw.find(p.weights.numpy().tobytes()[-200:])
    raw[i:i + 8] = b"\x22" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        SpatioTemporalPredictor.load(path)
