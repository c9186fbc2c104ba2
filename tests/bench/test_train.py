"""``aoc bench train``: output structure of the training-throughput benchmark; bf16 is timed only
where the CPU has native bf16 units."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from aocompanion.artefacts.machine import native_bf16
from aocompanion.bench.train import cpu_model
from tests.helpers import one_cpu


def test_bench_train_quick_structure():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "aocompanion.cli", "bench", "train", "--quick", "--json",
                          "--device", "cpu"], capture_output=True, text=True, check=True, env=env, timeout=300,
                         preexec_fn=one_cpu)
    res = json.loads(out.stdout)
    assert set(res) == {"_meta", "cpu"}
    meta = res["_meta"]
    assert meta["cpu_model"] == cpu_model() and meta["cpu_model"] != "unknown"
    assert meta["threads"] == 1 and meta["batch"] == 32 and meta["widths"] == ["quick"]
    assert meta["native_bf16"] == {"cpu": native_bf16("cpu")}
    timed = ("fp32", "bf16") if native_bf16("cpu") else ("fp32",)
    assert meta["precisions"] == {"cpu": list(timed)}
    assert set(meta["not_timed"]["cpu"]) == {"fp32", "bf16"} - set(timed)
    assert set(res["cpu"]) == {"dense", "lstm"}
    for kind, per_width in res["cpu"].items():
        assert set(per_width) == {"quick"}, kind
        entry = per_width["quick"]
        assert set(entry) == set(timed) | {"by_threads", "gflop_per_sample"} | ({"bf16_speedup"} if "bf16" in timed else set()), kind
        for precision in timed:
            m = entry[precision]
            assert m["samples_per_s"] > 0 and m["reps"] >= 3
            # samples/s is the batch over the median step time
            assert abs(m["samples_per_s"] * m["step_ms_p50"] / 1e3 - 32) < 0.05, (kind, precision)
        if "bf16" in timed:
            ratio = entry["bf16"]["samples_per_s"] / entry["fp32"]["samples_per_s"]
            assert abs(entry["bf16_speedup"] - ratio) < 1e-2 * ratio, kind
        # at one thread and at all cores; the top level is the all-cores run
        counts = meta["thread_counts"]
        assert counts == [1]  # one thread and all the cores it may use: one here
        assert set(entry["by_threads"]) == {str(t) for t in counts}
        for t, run in entry["by_threads"].items():
            assert all(run[p]["threads"] == int(t) for p in timed)
        assert entry["fp32"] == entry["by_threads"][str(max(counts))]["fp32"]
        # the step's FLOPs (the quick dense CNN: a few hundredths of a GFLOP per sample) and the
        # achieved rate below the nominal peak (1.5: the turbo clock is not the nominal one)
        assert 0.001 < entry["gflop_per_sample"] < 1.0, kind
        m = entry["fp32"]
        assert m["gflop_s"] == pytest.approx(entry["gflop_per_sample"] * m["samples_per_s"], rel=0.02)
        if meta["peak"]["ghz"]:
            assert 0 < m["peak_fraction"] < 1.5, (kind, m)


@pytest.mark.slow
def test_bench_train_times_the_compiled_step_beside_eager_fp32():
    """--compile: the compiled step (Trainer(compile=True)) is timed beside eager fp32 in turns,
    its compilation reported apart; a preset whose step equals an earlier one's is not timed
    twice (medium's dense CNN is the paper's)."""
    import torch

    from aocompanion.bench.train import COMPILED, _measure, _step_config

    before = torch.get_num_threads()
    out = _measure("dense", "quick", torch.device("cpu"), warmup=2, min_reps=2, max_reps=2, budget_s=0.5,
                   threads=1, compiled=True)
    assert torch.get_num_threads() == before
    assert {"fp32", COMPILED, "compiled_speedup"} <= set(out)
    assert out[COMPILED]["compile_s"] > 0 and out[COMPILED]["reps"] == out["fp32"]["reps"] >= 2
    ratio = out[COMPILED]["samples_per_s"] / out["fp32"]["samples_per_s"]
    assert out["compiled_speedup"] == pytest.approx(ratio, rel=1e-2)
    assert _step_config("dense", "medium") == _step_config("dense", "paper")
    assert _step_config("lstm", "medium") != _step_config("lstm", "paper")
