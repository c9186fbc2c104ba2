"""The CPU a result comes from is told apart by more than its name (aocompanion.artefacts.machine)."""

from aocompanion.artefacts import machine


def test_two_parts_with_one_name_get_two_identities(monkeypatch):
    monkeypatch.setattr(machine, "_cpu_name", lambda: "Intel(R) Xeon(R) Processor")
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {"cpu family": "6", "model": "85", "flags": "sse avx2 avx512f"})
    old = machine.cpu_model()
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {"cpu family": "6", "model": "143",
                                                      "flags": "avx512f avx512_bf16 amx_bf16 amx_int8"})
    new = machine.cpu_model()
    assert old == "Intel(R) Xeon(R) Processor [6/85; avx512f; no avx512_bf16, amx_bf16, amx_int8]"
    assert new == "Intel(R) Xeon(R) Processor [6/143; avx512f, avx512_bf16, amx_bf16, amx_int8]"


def test_without_cpuinfo_the_name_alone(monkeypatch):
    monkeypatch.setattr(machine, "_cpu_name", lambda: "Some CPU")
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {})
    assert machine.cpu_model() == "Some CPU"


def test_this_machine_is_identified():
    m = machine.cpu_model()
    assert m and m != "unknown"
