"""Learned controllers in the loop protocol: shapes, batching, normalisation, u = M s."""

from __future__ import annotations

import pytest
import torch

from aocompanion.control.learned import DenseController, LSTMController, load_controller
from aocompanion.models import ConvLSTMPredictor, DenseCNN
from aocompanion.models.convlstm import LSTMConfig
from aocompanion.models.dense import DenseConfig
from aocompanion.sim.protocol import ControlContext, Controller, Observation
from aocompanion.train.checkpoint import CheckpointError, save_checkpoint

N_ACT = 40
SCALE = 0.2


def _context(seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.arange(16) - 7.5
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    mask = (xx**2 + yy**2 <= 64) & (xx**2 + yy**2 >= 4)
    n_slopes = 2 * int(mask.sum())
    D = torch.randn(n_slopes, N_ACT, generator=g)
    return ControlContext(interaction_matrix=D, command_matrix=torch.linalg.pinv(D), valid_subapertures=mask,
                          loop_delay=2, frame_rate_hz=800.0, device=torch.device("cpu"))


def _obs(frame, slopes):
    return Observation(frame=frame, pol_slopes=slopes, residual_slopes=slopes,
                       command=torch.zeros(slopes.shape[0], N_ACT))


def _models(mask):
    torch.manual_seed(0)
    dense = DenseCNN(DenseConfig(width=8, blocks=2, layers=2, history=5), mask=mask)
    torch.nn.init.normal_(dense.head.weight, std=0.2)
    lstm = ConvLSTMPredictor(LSTMConfig(encoder=8, history=5), mask=mask)
    return {"dense": DenseController(dense, SCALE), "lstm": LSTMController(lstm, SCALE)}


def _run(ctrl, ctx, slopes):  # slopes [T, B, n_slopes]
    ctrl.reset(ctx, slopes.shape[1])
    return torch.stack([ctrl.step(_obs(t, s)) for t, s in enumerate(slopes)])


@pytest.mark.parametrize("kind", ["dense", "lstm"])
def test_shapes_and_batch_independence(kind):
    ctx = _context()
    ctrl = _models(ctx.valid_subapertures)[kind]
    assert isinstance(ctrl, Controller) and ctrl.latency is None and ctrl.name == kind
    slopes = torch.randn(8, 4, ctx.n_slopes, generator=torch.Generator().manual_seed(1)) * SCALE
    batched = _run(ctrl, ctx, slopes)
    assert batched.shape == (8, 4, N_ACT) and batched.dtype == torch.float32
    alone = _run(ctrl, ctx, slopes[:, 2:3])
    torch.testing.assert_close(alone[:, 0], batched[:, 2], rtol=1e-5, atol=1e-6)
    # reset clears the history / state
    torch.testing.assert_close(_run(ctrl, ctx, slopes), batched, rtol=0, atol=0)


def test_identity_model_gives_u_equals_M_s():
    ctx = _context()
    model = DenseCNN(DenseConfig(width=4, blocks=1, layers=1, history=3), mask=ctx.valid_subapertures)
    ctrl = DenseController(model, SCALE)  # untrained: zero head, i.e. "predict the last frame"
    slopes = torch.randn(5, 2, ctx.n_slopes, generator=torch.Generator().manual_seed(2))
    u = _run(ctrl, ctx, slopes)
    torch.testing.assert_close(u, slopes @ ctx.command_matrix.T, rtol=1e-5, atol=1e-5)


def test_dense_history_pads_with_the_oldest_frame():
    ctx = _context()
    seen = []

    class Spy(DenseCNN):
        def forward(self, x):
            seen.append(x.clone())
            return super().forward(x)

    ctrl = DenseController(Spy(DenseConfig(width=4, blocks=1, layers=1, history=4), mask=ctx.valid_subapertures), SCALE)
    slopes = torch.randn(6, 1, ctx.n_slopes, generator=torch.Generator().manual_seed(3))
    _run(ctrl, ctx, slopes)
    maps = ctx.slopes_to_maps(slopes[:, 0]) / SCALE  # [6, 2, 16, 16]
    second = seen[1][0].reshape(4, 2, 16, 16)  # after two frames: f0, f0, f0, f1
    torch.testing.assert_close(second, torch.stack([maps[0], maps[0], maps[0], maps[1]]))
    last = seen[5][0].reshape(4, 2, 16, 16)  # full history: frames 2..5, oldest first
    torch.testing.assert_close(last, maps[2:6])


def _lstm(ctx, history=4, encoder=6):
    torch.manual_seed(1)
    model = ConvLSTMPredictor(LSTMConfig(encoder=encoder, history=history), mask=ctx.valid_subapertures)
    torch.nn.init.normal_(model.head.weight, std=0.2)  # a head that changes the state's effect
    return model


def test_lstm_window_runs_the_trained_function_on_the_last_frames():
    """Window mode (the default) computes, every frame, what training scored: the network
    over the last ``history`` frames from the zero state (``model(x)``, oldest first), padded
    with the oldest frame before ``history`` frames exist. Stateful mode carries the state,
    which after more than ``history`` frames gives another command (the head is not zero)."""
    ctx = _context()
    model = _lstm(ctx)
    slopes = torch.randn(9, 2, ctx.n_slopes, generator=torch.Generator().manual_seed(5)) * SCALE
    u = _run(LSTMController(model, SCALE), ctx, slopes)
    maps = torch.stack([ctx.slopes_to_maps(s) / SCALE for s in slopes], dim=1)  # [B, 9, 2, n, n]
    with torch.no_grad():
        for t in range(9):
            window = maps[:, max(0, t - 3):t + 1]
            window = torch.cat([window[:, :1].expand(-1, 4 - window.shape[1], -1, -1, -1), window], dim=1)
            expected = ctx.maps_to_slopes(model(window) * SCALE) @ ctx.command_matrix.T
            torch.testing.assert_close(u[t], expected, rtol=1e-5, atol=1e-5, msg=f"frame {t}")
    stateful = _run(LSTMController(model, SCALE, memory="stateful"), ctx, slopes)
    # after exactly ``history`` frames both have run the same steps from the zero state
    torch.testing.assert_close(stateful[3], u[3], rtol=1e-5, atol=1e-5)
    # a state carried past the window's length: a few per cent apart, not last bits
    assert not torch.allclose(stateful[8], u[8], rtol=1e-3, atol=1e-6)


def test_lstm_observe_matches_step():
    """Frames shown with ``observe`` (the warm-up before the switch) leave the controller where
    ``step`` would: the commands that follow are the same bits, in either memory."""
    ctx = _context()
    slopes = torch.randn(8, 2, ctx.n_slopes, generator=torch.Generator().manual_seed(6)) * SCALE
    for memory in LSTMController.MEMORIES:
        stepped, watched = LSTMController(_lstm(ctx), SCALE, memory=memory), LSTMController(_lstm(ctx), SCALE, memory=memory)
        a = _run(stepped, ctx, slopes)
        watched.reset(ctx, 2)
        for t in range(5):
            watched.observe(_obs(t, slopes[t]))
        b = torch.stack([watched.step(_obs(t, slopes[t])) for t in range(5, 8)])
        torch.testing.assert_close(b, a[5:], rtol=0, atol=0, msg=memory)


def test_lstm_memory_is_checked():
    with pytest.raises(ValueError, match="memory must be one of"):
        LSTMController(_lstm(_context()), SCALE, memory="forever")


def test_load_controller_from_checkpoint(tmp_path):
    ctx = _context()
    ctrl = _models(ctx.valid_subapertures)["lstm"]
    m = ctrl.model
    save_checkpoint(tmp_path / "best.pt", {"kind": "lstm", "model_config": m.config.to_dict(),
                                           "mask": ctx.valid_subapertures, "scale_arcsec": SCALE,
                                           "model": m.state_dict(), "train_config": {"prior": False}})
    loaded = load_controller(tmp_path)
    assert isinstance(loaded, LSTMController) and loaded.name == "lstm-noprior"
    slopes = torch.randn(4, 3, ctx.n_slopes, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(_run(loaded, ctx, slopes), _run(ctrl, ctx, slopes), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="not 'dense'"):
        load_controller(tmp_path / "best.pt", kind="dense")
    other = _context()
    bad_mask = other.valid_subapertures.clone()
    bad_mask[0, 0] = True
    bad = ControlContext(other.interaction_matrix, other.command_matrix, bad_mask, 2, 800.0, other.device)
    with pytest.raises(ValueError, match="different valid-subaperture mask"):
        loaded.reset(bad, 1)
