"""Export parity: the torch.export program and its ONNX (run by ONNX Runtime) match eager
within 1e-5, at a batch other than the example's, with no deprecation warning from the export."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from aocompanion.models import build_predictor
from aocompanion.train.checkpoint import save_checkpoint
from aocompanion.train.export import export


def _checkpoint(tmp_path, kind, config):
    torch.manual_seed(5)
    mask = torch.ones(16, 16, dtype=torch.bool)
    mask[:2, :2] = False
    model = build_predictor(kind, config, mask=mask)
    torch.nn.init.normal_(model.head.weight, std=0.1)  # not the zero-initialised head
    if getattr(model, "skip", None) is not None and model.config.skip == "modal":
        g = torch.Generator().manual_seed(6)
        modes, _ = torch.linalg.qr(torch.randn(2 * 16 * 16, model.config.modes, generator=g))
        model.skip.load_filter((modes.T.reshape(-1, 2, 16, 16) * mask).contiguous(),
                               torch.randn(model.config.modes, model.config.history, generator=g) * 0.3)
    path = save_checkpoint(tmp_path / "best.pt", {
        "kind": kind, "model_config": model.config.to_dict(), "mask": mask, "scale_arcsec": 0.3,
        "history": model.config.history, "lead": 2, "model": model.state_dict()})
    return model.eval(), path


CASES = [("dense", dict(width=8, blocks=2, layers=3)), ("lstm", dict(encoder=16, predictor=2)),
         ("dense", dict(width=8, blocks=2, layers=2, history=5, skip="modal", modes=7)),
         ("lstm", dict(encoder=8, predictor=2, history=5, skip="modal", modes=7))]


@pytest.mark.parametrize("kind, config", CASES)
@pytest.mark.parametrize("fmt", ["exported", "onnx"])
def test_export_parity(tmp_path, kind, config, fmt):
    model, ck = _checkpoint(tmp_path, kind, config)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = export(tmp_path, fmt)
    deprecations = [str(w.message) for w in caught if issubclass(w.category, (DeprecationWarning, FutureWarning))]
    assert deprecations == []
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["kind"] == kind and meta["scale_arcsec"] == 0.3 and np.array(meta["mask"]).shape == (16, 16)
    g = torch.Generator().manual_seed(0)
    batch = 3  # the batch axis is dynamic
    if kind == "dense":
        inputs = (torch.randn(batch, 2 * model.config.history, 16, 16, generator=g),)
        with torch.no_grad():
            expected = (model(*inputs),)
    else:
        state = model.initial_state(batch)
        if len(state) == 5:  # the modal skip's frame buffer: exported at its steady-state length
            state = (*state[:4], torch.zeros(batch, model.config.history, 2, 16, 16))
        state = tuple(torch.randn(s.shape, generator=g) * 0.3 for s in state)
        inputs = (torch.randn(batch, 2, 16, 16, generator=g), *state)
        with torch.no_grad():
            pred, new_state = model.step(inputs[0], inputs[1:])
        expected = (pred, *new_state)
    if fmt == "exported":
        assert out.suffix == ".pt2"
        loaded = torch.export.load(str(out)).module()
        with torch.no_grad():
            got = loaded(*inputs)
        got = (got,) if isinstance(got, torch.Tensor) else tuple(got)
    else:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        names = [i.name for i in sess.get_inputs()]
        got = tuple(torch.from_numpy(a) for a in sess.run(None, {n: t.numpy() for n, t in zip(names, inputs)}))
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert a.shape == b.shape
        assert (a - b).abs().max() <= 1e-5


def test_export_rejects_unknown_format(tmp_path):
    _checkpoint(tmp_path, *CASES[0])
    with pytest.raises(ValueError, match="export format"):
        export(tmp_path, "tflite")
    with pytest.raises(ValueError, match="'torchscript' is no longer written.*use 'exported'"):
        export(tmp_path, "torchscript")
