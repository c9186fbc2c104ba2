"""Inference runtimes (issue 11 §4): fp32 runtimes keep the 1e-5 parity with eager, reduced
precisions stay close to fp32 in a short closed loop, the specs reject what they cannot run."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from aocompanion.control.learned import DenseController, LSTMController
from aocompanion.models import ConvLSTMPredictor, DenseCNN
from aocompanion.models.convlstm import LSTMConfig
from aocompanion.models.dense import DenseConfig
from aocompanion.models.runtime import SUPPORTED, RuntimeSpec, compile_predictor, export_module
from aocompanion.sim.protocol import ControlContext, Observation

N_ACT = 40
SCALE = 0.2


def _context(seed=0):  # as tests/control/test_learned.py: an annular 16x16 grid, random D
    g = torch.Generator().manual_seed(seed)
    c = torch.arange(16) - 7.5
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    mask = (xx**2 + yy**2 <= 64) & (xx**2 + yy**2 >= 4)
    D = torch.randn(2 * int(mask.sum()), N_ACT, generator=g)
    return ControlContext(interaction_matrix=D, command_matrix=torch.linalg.pinv(D), valid_subapertures=mask,
                          loop_delay=2, frame_rate_hz=800.0, device=torch.device("cpu"))


def _run(ctrl, ctx, slopes):  # slopes [T, B, n_slopes] -> commands [T, B, n_act]
    ctrl.reset(ctx, slopes.shape[1])
    return torch.stack([ctrl.step(Observation(frame=t, pol_slopes=s, residual_slopes=s,
                                              command=torch.zeros(s.shape[0], N_ACT)))
                        for t, s in enumerate(slopes)])

HAS_OV = importlib.util.find_spec("openvino") is not None
# inductor compiles for 5-30 s per shape: covered by the dense case only
FP32 = [r for r, p in SUPPORTED.items() if "fp32" in p and r != "inductor" and (r != "openvino" or HAS_OV)]
BF16 = ["eager"] + (["openvino"] if HAS_OV else [])


def _models(mask=None):
    torch.manual_seed(0)
    dense = DenseCNN(DenseConfig(width=8, blocks=2, layers=2, history=5, skip="modal", modes=7), mask=mask)
    lstm = ConvLSTMPredictor(LSTMConfig(encoder=8, history=5, skip="modal", modes=7), mask=mask)
    g = torch.Generator().manual_seed(6)
    for m in (dense, lstm):
        torch.nn.init.normal_(m.head.weight, std=0.2)  # not the zero head
        modes, _ = torch.linalg.qr(torch.randn(2 * 16 * 16, 7, generator=g))
        m.skip.load_filter(modes.T.reshape(7, 2, 16, 16).contiguous(), torch.randn(7, 5, generator=g) * 0.3)
    return {"dense": dense, "lstm": lstm}


def _inputs(model, kind, batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    _, example, _, _ = export_module(model, kind, batch=batch)
    return tuple(torch.randn(t.shape, generator=g) * (1.0 if i == 0 else 0.3) for i, t in enumerate(example))


@pytest.mark.parametrize("kind", ["dense", "lstm"])
@pytest.mark.parametrize("runtime", FP32)
def test_fp32_runtimes_match_eager_within_1e5_at_any_batch(kind, runtime):
    model = _models()[kind]
    pred = compile_predictor(model, RuntimeSpec(runtime, "fp32", 1))
    module = export_module(model, kind)[0]
    for batch in (1, 3):  # a new batch size: static-shape runtimes compile again
        inputs = _inputs(model, kind, batch, seed=batch)
        with torch.no_grad():
            expected = module(*inputs)
        expected = (expected,) if isinstance(expected, torch.Tensor) else expected
        got = pred(*inputs)
        assert len(got) == len(expected)
        for a, b in zip(got, expected):
            assert a.dtype == torch.float32 and a.shape == b.shape
            assert (a - b).abs().max() <= 1e-5


def test_eager_fp32_is_the_module_bit_for_bit_and_outputs_are_not_runtime_buffers():
    model = _models()["dense"]
    x = _inputs(model, "dense", 2)
    with torch.no_grad():
        expected = model(*x)
    assert torch.equal(compile_predictor(model, RuntimeSpec())(*x)[0], expected)
    if HAS_OV:  # OpenVINO's output tensors are reused by the next call: ours must be copies
        pred = compile_predictor(model, RuntimeSpec("openvino", "fp32", 1))
        first = pred(*x)[0]
        kept = first.clone()
        pred(*_inputs(model, "dense", 2, seed=9))
        assert torch.equal(first, kept)


def test_inductor_fp32_matches_and_bf16_runs():
    model = _models()["dense"]
    x = _inputs(model, "dense", 1)
    with torch.no_grad():
        expected = model(*x)
    got = compile_predictor(model, RuntimeSpec("inductor", "fp32", 1))(*x)[0]
    assert (got - expected).abs().max() <= 1e-5
    bf = compile_predictor(model, RuntimeSpec("inductor", "bf16", 1))(*x)[0]
    assert bf.dtype == torch.float32
    # bf16 keeps 8 significant bits: relative RMS error ~ 2^-8 per operation, a few 1e-3 here
    assert ((bf - expected).pow(2).mean().sqrt() / expected.pow(2).mean().sqrt()) < 2e-2


# Tolerance of the reduced-precision loop: bf16 rounds each activation and weight to 8
# significant bits (relative 2^-9 = 2e-3); through the layers, the modal filter and (ConvLSTM)
# 12 frames of carried state the commands moved by 0.4-0.5 % RMS and at the worst actuator
# (eager and OpenVINO bf16, both models). 1.5 % / 2 % leave 3-4x for other CPUs' kernels; a
# wrong runtime (a missed layout or dtype conversion, a stale state, another network) is off
# by tens of %. The closed-loop K Strehl criterion (0.002) is closed_loop_parity's, on a
# trained network: too slow for a unit test.
REL_RMS_TOL, REL_MAX_TOL = 0.015, 0.02


@pytest.mark.parametrize("kind", ["dense", "lstm"])
@pytest.mark.parametrize("runtime", BF16)
def test_bf16_controller_stays_close_to_fp32_in_a_short_paired_loop(kind, runtime):
    ctx = _context()
    model = _models(ctx.valid_subapertures)[kind]
    cls = DenseController if kind == "dense" else LSTMController
    slopes = torch.randn(12, 4, ctx.n_slopes, generator=torch.Generator().manual_seed(1)) * SCALE
    ref = _run(cls(model, SCALE), ctx, slopes)  # [T, B, n_act]
    test = _run(cls(model, SCALE, runtime=runtime, precision="bf16", threads=1), ctx, slopes)
    assert test.shape == ref.shape and test.dtype == torch.float32
    err = test - ref
    scale = ref.pow(2).mean().sqrt()
    assert err.pow(2).mean().sqrt() <= REL_RMS_TOL * scale
    assert err.abs().max() <= REL_MAX_TOL * ref.abs().max()
    assert err.abs().max() > 0  # it did run in bf16, not silently in fp32


@pytest.mark.parametrize("kind", ["dense", "lstm"])
@pytest.mark.parametrize("runtime", [r for r in FP32 if r != "eager"])
def test_fp32_runtime_controller_keeps_1e5_parity_and_batch_invariance(kind, runtime):
    ctx = _context()
    model = _models(ctx.valid_subapertures)[kind]
    cls = DenseController if kind == "dense" else LSTMController
    slopes = torch.randn(8, 3, ctx.n_slopes, generator=torch.Generator().manual_seed(2)) * SCALE
    ref = _run(cls(model, SCALE), ctx, slopes)
    ctrl = cls(model, SCALE, runtime=runtime, threads=1)
    batched = _run(ctrl, ctx, slopes)
    # commands are M (nm/arcsec) times slopes: 1e-5 on the normalised maps, scaled by |M| SCALE
    tol = 1e-5 * SCALE * ctx.command_matrix.abs().sum(1).max()
    assert (batched - ref).abs().max() <= tol
    alone = _run(ctrl, ctx, slopes[:, 1:2])
    assert (alone[:, 0] - batched[:, 1]).abs().max() <= tol


def test_specs_and_controllers_reject_what_they_cannot_run():
    with pytest.raises(ValueError, match="RuntimeSpec.runtime"):
        RuntimeSpec("tensorrt")
    with pytest.raises(ValueError, match="RuntimeSpec.precision"):
        RuntimeSpec("torchscript", "bf16")
    with pytest.raises(ValueError, match="RuntimeSpec.threads"):
        RuntimeSpec("eager", "fp32", 0)
    model = _models()["dense"]
    with pytest.raises(ValueError, match="calibration"):
        compile_predictor(model, RuntimeSpec("onnxruntime", "int8"))
    with pytest.raises(ValueError, match="int8"):
        DenseController(model, SCALE, runtime="onnxruntime", precision="int8")
    with pytest.raises(TypeError, match="no runtime interface"):
        compile_predictor(torch.nn.Linear(2, 2))


def _int8_units() -> bool:
    """VNNI or AMX-INT8: where onnxruntime's int8 kernels keep their precision (without them,
    its u8s8 path saturates: 0.109 relative error measured on a Skylake-class Xeon, 6/85)."""
    from aocompanion.artefacts.machine import _cpuinfo

    flags = set(_cpuinfo().get("flags", "").split())
    return bool(flags & {"avx512_vnni", "avx_vnni", "amx_int8"})


@pytest.mark.skipif(not _int8_units(), reason="the CPU has no VNNI or AMX-INT8 unit (int8 precision is not "
                                              "that of the deployment CPUs)")
def test_onnxruntime_int8_with_calibration_runs_close():
    model = _models()["dense"]
    x = _inputs(model, "dense", 1)
    cal = [_inputs(model, "dense", 1, seed=s) for s in range(4)]
    got = compile_predictor(model, RuntimeSpec("onnxruntime", "int8", 1), calibration=cal)(*x)[0]
    with torch.no_grad():
        expected = model(*x)
    # 8-bit activations and weights: a few % RMS
    assert ((got - expected).pow(2).mean().sqrt() / expected.pow(2).mean().sqrt()) < 0.1


def test_experiment_presets_run_dense_networks_in_their_engine(tmp_path):
    """``ExperimentPreset.dense_runtime`` reaches the dense controllers of the experiments (the
    ConvLSTM stays the eager module), the engine is named in the results' identity, and a bad
    engine is refused naming the parameter."""
    from aocompanion.models.weights import save_checkpoint
    from aocompanion.paper import experiments as E

    ctx = _context()
    models = _models(ctx.valid_subapertures)
    for kind, m in models.items():
        save_checkpoint(tmp_path / kind / "best.pt", {"kind": kind, "model_config": m.config.to_dict(),
                                                     "mask": ctx.valid_subapertures, "scale_arcsec": SCALE,
                                                     "model": m.state_dict(), "train_config": {"prior": True}})
    engine = E.experiment_preset("smoke", dense_runtime="eager", dense_precision="bf16")
    ctrls = E.standard_controllers({k: tmp_path / k for k in models}, oracle=False, preset=engine)
    dense, lstm = ctrls["dense"](None), ctrls["lstm"](None)
    assert dense.runtime == RuntimeSpec("eager", "bf16", 1) and dense.identity() == "dense (eager-bf16-1t)"
    assert lstm.runtime.is_reference and lstm.identity() == "lstm"
    # eager fp32 (every preset but medium) is the module itself, as before
    ref = E.standard_controllers({"dense": tmp_path / "dense"}, oracle=False, preset="smoke")["dense"](None)
    assert ref.runtime.is_reference and ref.identity() == "dense"
    slopes = torch.randn(6, 3, ctx.n_slopes, generator=torch.Generator().manual_seed(2)) * 0.2
    torch.testing.assert_close(_run(ref, ctx, slopes), _run(DenseController(models["dense"], SCALE), ctx, slopes),
                               rtol=0, atol=0)
    assert E.experiment_preset("medium").dense_runtime_kw == dict(runtime="openvino", precision="fp32", threads=1)
    with pytest.raises(ValueError, match="dense_runtime"):
        E.experiment_preset("smoke", dense_runtime="tensorrt")
    with pytest.raises(ValueError, match="dense_precision"):
        E.experiment_preset("smoke", dense_runtime="eager", dense_precision="int8")


def test_onnxruntime_is_an_optional_engine_named_when_missing(monkeypatch):
    """Without ONNX Runtime installed, asking for its engine says which extra to install."""
    from aocompanion.models import runtime

    real = importlib.util.find_spec
    monkeypatch.setattr(runtime.importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(ImportError, match=r"aocompanion\[onnxruntime\]"):
        runtime._onnxruntime(b"", [], RuntimeSpec("onnxruntime", "fp32", 1), None)
