"""Predictor and discriminator architectures (issue 4, "what it must show" 1)."""

from __future__ import annotations

import pytest
import torch

from aocompanion.models import ConvLSTMPredictor, DenseCNN, Discriminator, build_predictor
from aocompanion.models.convlstm import LSTMConfig, lstm_parameter_count
from aocompanion.models.dense import DenseConfig, dense_parameter_count
from aocompanion.models.discriminator import DiscriminatorConfig, discriminator_parameter_count
from aocompanion.sim.protocol import maps_to_slopes
from aocompanion.train.presets import PRESETS


def _n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def _disc_mask(n: int = 16) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(n) - 7.5, torch.arange(n) - 7.5, indexing="ij")
    r2 = xx**2 + yy**2
    return (r2 <= 64) & (r2 >= 2)


def test_paper_widths_shapes_and_parameter_counts():
    torch.manual_seed(0)
    p = PRESETS["paper"]
    dense, lstm, disc = DenseCNN(p.dense), ConvLSTMPredictor(p.lstm), Discriminator(p.discriminator)
    y_dense = dense(torch.randn(3, 40, 16, 16))
    y_lstm = lstm(torch.randn(3, 20, 2, 16, 16))
    logits = disc(torch.randn(3, 2, 16, 16))
    print(f"\npaper widths: dense {_n_params(dense)} parameters, out {list(y_dense.shape)}; "
          f"ConvLSTM {_n_params(lstm)}, out {list(y_lstm.shape)}; "
          f"discriminator {_n_params(disc)}, out {list(logits.shape)}")
    assert y_dense.shape == (3, 2, 16, 16) and y_lstm.shape == (3, 2, 16, 16) and logits.shape == (3,)
    # Hand-computed from the architecture (3x3 conv: 9*c_in*c_out + c_out, PReLU: 1 alpha):
    # block 1 inputs 40,72,104,136,168 channels; blocks 2-3 inputs 32..160; two 1x1 transitions
    # (200->32, 192->32) and a 1x1 head 192->2.
    by_hand = sum(9 * c * 32 + 32 + 1 for c in (40, 72, 104, 136, 168)) \
        + 2 * sum(9 * c * 32 + 32 + 1 for c in (32, 64, 96, 128, 160)) \
        + (200 * 32 + 33) + (192 * 32 + 33) + (192 * 2 + 2)
    assert _n_params(dense) == dense_parameter_count(p.dense) == by_hand == 439_731
    # encoder ConvLSTM 2+128 -> 4*128 gates, predictor 128+2 -> 4*2, head 2 -> 2
    lstm_by_hand = (9 * 130 * 512 + 512) + (9 * 130 * 8 + 8) + (2 * 2 + 2)
    assert _n_params(lstm) == lstm_parameter_count(p.lstm) == lstm_by_hand == 608_926
    # 2->64->128->256->512 stride-2 3x3 convs (16->8->4->2->1), then 512 -> 1
    disc_by_hand = (9 * 2 * 64 + 64) + (9 * 64 * 128 + 128) + (9 * 128 * 256 + 256) \
        + (9 * 256 * 512 + 512) + 513
    assert _n_params(disc) == discriminator_parameter_count(p.discriminator) == disc_by_hand == 1_550_913


@pytest.mark.parametrize("preset", ["smoke", "quick"])
def test_formulas_match_modules_for_other_presets(preset):
    p = PRESETS[preset]
    assert _n_params(DenseCNN(p.dense)) == dense_parameter_count(p.dense)
    assert _n_params(ConvLSTMPredictor(p.lstm)) == lstm_parameter_count(p.lstm)
    assert _n_params(Discriminator(p.discriminator)) == discriminator_parameter_count(p.discriminator)


def test_dense_skip_and_mask():
    torch.manual_seed(1)
    mask = _disc_mask()
    m = DenseCNN(DenseConfig(width=8, blocks=2, layers=2), mask=mask)
    x = torch.randn(2, 40, 16, 16)
    # the head starts at zero, so the untrained model is the skip connection alone
    assert torch.equal(m(x), x[:, -2:] * mask)
    torch.nn.init.normal_(m.head.weight)
    y = m(x)
    assert torch.all(y[:, :, ~mask] == 0) and y[:, :, mask].abs().sum() > 0
    assert not torch.allclose(y, x[:, -2:] * mask)


def test_convlstm_step_equals_sequence_and_is_causal():
    torch.manual_seed(2)
    m = ConvLSTMPredictor(LSTMConfig(encoder=16, predictor=4), mask=_disc_mask()).eval()
    x = torch.randn(3, 12, 2, 16, 16)
    with torch.no_grad():
        seq_all = m(x, return_all=True)
        assert torch.equal(seq_all[:, -1], m(x))
        state = m.initial_state(3)
        steps = []
        for t in range(x.shape[1]):
            y, state = m.step(x[:, t], state)
            steps.append(y)
        torch.testing.assert_close(torch.stack(steps, 1), seq_all, rtol=0, atol=1e-6)
        # causality: changing frames after t leaves predictions up to t unchanged
        t = 6
        x2 = x.clone()
        x2[:, t + 1:] = torch.randn_like(x2[:, t + 1:]) * 10
        seq2 = m(x2, return_all=True)
        assert torch.equal(seq2[:, : t + 1], seq_all[:, : t + 1])
        assert not torch.allclose(seq2[:, t + 1:], seq_all[:, t + 1:])


def test_convlstm_batch_members_are_independent():
    torch.manual_seed(3)
    m = ConvLSTMPredictor(LSTMConfig(encoder=8)).eval()
    x = torch.randn(4, 5, 2, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(m(x)[2:3], m(x[2:3]), rtol=0, atol=1e-6)


def test_discriminator_gradient_reaches_input():
    d = Discriminator(DiscriminatorConfig(channels=(8, 16, 32, 64)))
    x = torch.randn(2, 2, 16, 16, requires_grad=True)
    d(x).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


@pytest.mark.parametrize("bad, message", [
    (lambda: DenseConfig(width=0), "DenseConfig.width"),
    (lambda: DenseConfig(history=2.5), "DenseConfig.history"),
    (lambda: LSTMConfig(kernel=4), "LSTMConfig.kernel"),
    (lambda: LSTMConfig(encoder=-1), "LSTMConfig.encoder"),
    (lambda: DiscriminatorConfig(channels=(64, 32)), "non-decreasing"),
    (lambda: DiscriminatorConfig(negative_slope=1.5), "negative_slope"),
    (lambda: build_predictor("gru"), "model kind"),
    (lambda: DenseCNN(DenseConfig(), mask=torch.ones(8, 8, dtype=torch.bool)), "mask must be"),
])
def test_invalid_configurations_name_the_parameter(bad, message):
    with pytest.raises(ValueError, match=message):
        bad()


def test_bench_infer_structure():
    from aocompanion.artefacts.machine import native_bf16
    from aocompanion.bench.infer import bench_infer

    result = bench_infer(quick=True, device="cpu")
    print("\n", {m: {w: {r: v.get("p50_ms") for r, v in rt.items()} for w, rt in ws.items()}
                 for m, ws in result["cpu"].items()})
    assert set(result) == {"_meta", "cpu"}
    for model in ("dense", "lstm"):
        for width in ("paper", "quick"):
            runtimes = result["cpu"][model][width]
            assert {"eager", "torchscript", "onnxruntime"} <= set(runtimes)
            for r in runtimes.values():
                assert 0 < r["p50_ms"] <= r["p99_ms"] and r["gflop_s"] > 0
            for label, r in runtimes.items():
                if label != "best":
                    assert 5 <= r["reps"] <= result["_meta"]["reps"], label
            # bf16 only where the CPU has native bf16 units (emulated bf16 is not a candidate)
            has_bf16 = any(r.get("precision") == "bf16" for r in runtimes.values())
            assert has_bf16 == result["_meta"]["native_bf16"] == native_bf16("cpu")
    assert ("bf16" in result["_meta"]["not_timed"]) == (not native_bf16("cpu"))


def test_dense_linear_skip_starts_as_the_newest_frame_and_counts_its_parameters():
    from aocompanion.models.dense import DenseCNN, DenseConfig, dense_parameter_count

    cfg = DenseConfig(width=4, blocks=2, layers=2, skip="linear")
    net = DenseCNN(cfg)
    x = torch.randn(3, 40, 16, 16)
    torch.testing.assert_close(net(x), x[:, -2:])  # untrained: head is zero, skip = newest frame
    assert sum(p.numel() for p in net.parameters()) == dense_parameter_count(cfg)
    with pytest.raises(ValueError, match="skip"):
        DenseConfig(skip="mean")


def _random_linear_predictor(mask: torch.Tensor, modes: int = 12, history: int = 6, seed: int = 0):
    """A 'modal' LinearPredictor with a random orthonormal slope basis and random taps."""
    from aocompanion.control.linear import LinearPredictor

    g = torch.Generator().manual_seed(seed)
    basis, _ = torch.linalg.qr(torch.randn(2 * int(mask.sum()), modes, generator=g, dtype=torch.float64))
    return LinearPredictor(basis, torch.randn(modes, history, generator=g) * 0.3, history=history)




@pytest.mark.parametrize("kind, widths", [("dense", dict(width=8, blocks=2, layers=2)),
                                          ("lstm", dict(encoder=8, predictor=4))])
def test_modal_skip_untrained_model_is_the_linear_predictor(kind, widths):
    """With the modal skip and the zero-initialised head, an untrained network predicts what
    the linear MMSE predictor it was loaded from predicts (same slopes to float32 rounding),
    and it stays a residual model: a non-zero head adds to that prediction."""
    from aocompanion.sim.protocol import slopes_to_maps

    mask = _disc_mask()
    lp = _random_linear_predictor(mask)
    torch.manual_seed(1)
    hist = torch.randn(3, lp.history, lp.n_slopes)
    expected = lp.predict(hist)
    model = build_predictor(kind, dict(widths, history=lp.history, skip="modal", modes=lp.n_modes), mask=mask).eval()
    model.skip.load_filter(*lp.map_filter(mask))
    assert _n_params(model) == (dense_parameter_count(model.config) if kind == "dense"
                                else lstm_parameter_count(model.config))  # the filter is not trained
    maps = slopes_to_maps(hist, mask)
    x = maps.reshape(3, -1, 16, 16) if kind == "dense" else maps
    with torch.no_grad():
        got = maps_to_slopes(model(x), mask)
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-5)
        torch.nn.init.normal_(model.head.weight, std=0.1)
        assert (maps_to_slopes(model(x), mask) - expected).abs().max() > 1e-3
    # the filter round-trips through the state dict (checkpoints hold it)
    fresh = build_predictor(kind, model.config.to_dict(), mask=mask).eval()
    fresh.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.equal(fresh(x), model(x))


def test_lstm_modal_skip_streams_like_the_sequence_and_pads_with_the_oldest_frame():
    mask = _disc_mask()
    lp = _random_linear_predictor(mask, history=5)
    torch.manual_seed(4)
    m = ConvLSTMPredictor(LSTMConfig(encoder=8, predictor=2, history=5, skip="modal", modes=lp.n_modes), mask=mask).eval()
    m.skip.load_filter(*lp.map_filter(mask))
    torch.nn.init.normal_(m.head.weight, std=0.1)
    x = torch.randn(2, 9, 2, 16, 16) * mask
    with torch.no_grad():
        seq_all = m(x, return_all=True)
        state = m.initial_state(2)
        for t in range(x.shape[1]):
            y, state = m.step(x[:, t], state)
            torch.testing.assert_close(y, seq_all[:, t], rtol=0, atol=1e-6)
            assert state[4].shape[1] == 5  # the padded frame history, H frames from the first step
        # after 2 frames the window is [x0, x0, x0, x0, x1]: the linear prediction of that
        m.head.weight.zero_()
        m.head.bias.zero_()
        y0, s = m.step(x[:, 0], m.initial_state(2))
        y1, _ = m.step(x[:, 1], s)
        window = torch.stack([x[:, 0]] * 4 + [x[:, 1]], dim=1)
        torch.testing.assert_close(maps_to_slopes(y1, mask), lp.predict(maps_to_slopes(window, mask)), rtol=0, atol=1e-5)


@pytest.mark.parametrize("bad, message", [
    (lambda: DenseConfig(skip="modal"), "DenseConfig.modes"),
    (lambda: DenseConfig(modes=5), "DenseConfig.modes"),
    (lambda: LSTMConfig(skip="modal", modes=0), "LSTMConfig.modes"),
    (lambda: LSTMConfig(skip="linear"), "LSTMConfig.skip"),
])
def test_modal_skip_configuration_errors(bad, message):
    with pytest.raises(ValueError, match=message):
        bad()


def test_modal_filter_rejects_wrong_shapes():
    from aocompanion.models.modal_filter import ModalFilter

    f = ModalFilter(modes=3, history=4, n_sub=16)
    with pytest.raises(ValueError, match="taps must be"):
        f.load_filter(torch.zeros(3, 2, 16, 16), torch.zeros(3, 5))
    with pytest.raises(ValueError, match="frames must be"):
        f(torch.zeros(1, 5, 2, 16, 16))


def test_bench_infer_carries_the_closed_loop_parity_of_its_winner(tmp_path, monkeypatch, gemini):
    """With a paper-width dense checkpoint, ``bench_infer`` runs the paired closed loop of the
    winning entry. The winner is forced to eager fp32 (the timing table is stubbed: this test
    checks the plumbing, the bench's timing has its own test), whose controller is the module
    bit for bit, so the paired Strehl must agree exactly; a quick-width checkpoint is refused."""
    from aocompanion.bench import infer as bench
    from aocompanion.models import build_predictor
    from aocompanion.train.checkpoint import save_checkpoint

    def ckpt(name, cfg):
        torch.manual_seed(0)
        model = build_predictor("dense", cfg.to_dict(), mask=gemini.wfs.valid.cpu())
        return save_checkpoint(tmp_path / name, {"kind": "dense", "model_config": model.config.to_dict(),
                                                 "mask": gemini.wfs.valid.cpu(), "scale_arcsec": 0.05,
                                                 "model": model.state_dict()})

    paper = ckpt("paper.pt", bench.WIDTHS["paper"]["dense"])
    table = {"eager-fp32-1t": {"runtime": "eager", "precision": "fp32", "threads": 1, "p50_ms": 1.0, "p99_ms": 1.1,
                               "gflop_s": 1.0}}
    table["best"] = {"entry": "eager-fp32-1t", **table["eager-fp32-1t"]}
    monkeypatch.setattr(bench, "_cpu_entries", lambda *a, **k: {k2: dict(v) for k2, v in table.items()})
    result = bench.bench_infer(quick=True, device="cpu", checkpoint=str(paper))
    par = result["parity"]
    assert par["entry"] == "eager-fp32-1t" and par["checkpoint"]["sha256"]
    assert set(par["per_magnitude"]) == {"8", "16"}
    for row in par["per_magnitude"].values():
        assert len(row["diff"]) == 2 and all(d == 0 for d in row["diff"])
    with pytest.raises(ValueError, match="paper-width"):
        bench.bench_infer(quick=True, device="cpu", checkpoint=str(ckpt("quick.pt", bench.WIDTHS["quick"]["dense"])))
