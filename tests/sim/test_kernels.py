"""The compiled kernels' fallback (``aocompanion.sim.kernels._Fused``): a failed compilation is
retried before the eager path, and a failed trace does not leave the thread in grad mode (which
would send every later kernel down the eager path, with other last bits)."""

from __future__ import annotations

import pytest
import torch

from aocompanion.sim import kernels


def _double(x: torch.Tensor) -> torch.Tensor:
    return 2 * x


class _FlakyCompiled:
    """Stands in for a compiled function whose first ``fail`` calls fail during tracing,
    after turning grad mode on (what dynamo's "Global grad_mode state changed while dynamo
    tracing" reports)."""

    def __init__(self, fail: int) -> None:
        self.fail, self.calls = fail, 0

    def __call__(self, x):
        self.calls += 1
        if self.calls <= self.fail:
            torch.set_grad_enabled(True)
            raise AssertionError("Global grad_mode state changed while dynamo tracing")
        return _double(x) + 0  # the "compiled" result


@pytest.fixture
def flaky(monkeypatch):
    monkeypatch.setenv("AOC_COMPILE", "1")

    def make(fail: int) -> kernels._Fused:
        f = kernels._Fused(_double, batched=(0,))
        f._compiled = _FlakyCompiled(fail)
        return f
    return make


def test_a_transient_compile_failure_is_retried_and_grad_mode_restored(flaky):
    f = flaky(fail=1)
    x = torch.arange(4.0)
    with torch.no_grad():
        out = f(x)
        assert not torch.is_grad_enabled()
    assert torch.equal(out, 2 * x) and f._compiled.calls == 2 and not f._failed


def test_a_persistent_compile_failure_runs_eagerly_from_then_on(flaky, caplog):
    f = flaky(fail=10)
    x = torch.arange(4.0)
    with torch.no_grad():
        out = f(x)
        assert not torch.is_grad_enabled()
        f(x)
    assert torch.equal(out, 2 * x) and f._failed
    assert f._compiled.calls == 1 + kernels._Fused.RETRIES  # not tried again after the fallback
    assert "running it eagerly" in caplog.text
