"""The machine a benchmark or a result comes from: results are bit-identical on one CPU
model only, so every benchmark and committed result records it."""

from __future__ import annotations

import functools
import platform
import subprocess

import torch

# the instruction sets that change which matmul kernels run (and so the last bits of a result,
# and whether bf16 training is native); listed in cpu_model() as present or absent
KERNEL_FLAGS = ("avx512f", "avx512_bf16", "amx_bf16", "amx_int8")


def cpu_model() -> str:
    """The CPU's model name with its family/model numbers and :data:`KERNEL_FLAGS`, e.g.
    ``"Intel(R) Xeon(R) Processor @ 2.00GHz [6/85; avx512f; no avx512_bf16, amx_bf16, amx_int8]"``.

    Why more than the name: virtual machines here report one name ("Intel(R) Xeon(R)
    Processor") for a Skylake-class part without bf16 and a Sapphire-Rapids-class one with AMX,
    which give other bits and other training speeds. The identification comes from
    /proc/cpuinfo; where that is missing, the bare name (lscpu, else the platform string)."""
    name = _cpu_name()
    info = _cpuinfo()
    if not info:
        return name
    flags = set(info.get("flags", "").split())
    have = [f for f in KERNEL_FLAGS if f in flags]
    lack = [f for f in KERNEL_FLAGS if f not in flags]
    ident = f"{info.get('cpu family', '?')}/{info.get('model', '?')}"
    return f"{name} [{ident}; {', '.join(have) or 'none of ' + KERNEL_FLAGS[0]}" + \
        (f"; no {', '.join(lack)}]" if lack else "]")


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo ({} where unreadable)."""
    out: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break
                k, _, v = line.partition(":")
                out[k.strip()] = v.strip()
    except OSError:
        return {}
    return out


def _cpu_name() -> str:
    """The CPU's model name (lscpu "Model name", else /proc/cpuinfo, else the platform's
    processor string, else "unknown")."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=True).stdout
        for line in out.splitlines():
            if line.strip().startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


@functools.lru_cache(maxsize=None)
def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none, e.g. macOS)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` does bf16 arithmetic natively, i.e. bf16 training can be faster.

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: oneDNN must have bf16 kernels
    (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``, which is already true on AVX-512 CPUs
    that only emulate bf16 by float32 conversion) *and* the CPU must have AMX-BF16 or
    AVX512-BF16 (/proc/cpuinfo flags ``amx_bf16`` / ``avx512_bf16``); without them bf16 runs
    but is slower than float32.
    """
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        mkldnn = torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        mkldnn = False
    return mkldnn and bool({"amx_bf16", "avx512_bf16"} & _cpu_flags())


def nominal_ghz() -> float | None:
    """The CPU clock /proc/cpuinfo reports ("cpu MHz"), in GHz; None where it reports none. On
    a virtual machine this is the host's nominal clock, not the turbo one."""
    try:
        return float(_cpuinfo()["cpu MHz"]) / 1e3
    except (KeyError, ValueError):
        return None


def flop_per_cycle(precision: str = "fp32") -> int:
    """Peak FLOP per cycle and core of the widest unit the CPU's flags show: fp32 64 with
    AVX-512F (two 16-lane FMA pipes), 32 with AVX2 + FMA (two 8-lane pipes), else 8; bf16 1024
    with AMX-BF16 (one TMUL tile product a cycle), 128 with AVX512-BF16, else as fp32. An
    estimate: a VM does not show how many FMA pipes the core has (one on some AVX-512 parts)."""
    flags = _cpu_flags()
    if precision == "bf16":
        if "amx_bf16" in flags:
            return 1024
        if "avx512_bf16" in flags:
            return 128
    if "avx512f" in flags:
        return 64
    if "avx2" in flags and "fma" in flags:
        return 32
    return 8


def peak_gflop_s(precision: str = "fp32", threads: int = 1) -> float | None:
    """Nominal peak GFLOP/s of ``threads`` cores: :func:`nominal_ghz` x :func:`flop_per_cycle`
    x threads (None where the clock is unknown)."""
    ghz = nominal_ghz()
    return None if ghz is None else round(ghz * flop_per_cycle(precision) * threads, 1)
