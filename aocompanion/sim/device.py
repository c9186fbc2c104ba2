"""Which torch device a command runs on, checked before any work starts.

``torch.device("cuda")`` is accepted on a machine without a GPU and fails only at the first
allocation (an AssertionError deep inside a simulation or a Dask worker), so every command
resolves its ``--device`` here first.
"""

from __future__ import annotations

import torch


def resolve_device(name: str | torch.device | None, default: str = "cpu") -> torch.device:
    """The torch device ``name`` ('cpu', 'cuda', 'cuda:N'; None gives ``default``, where
    'auto' means cuda when present); ValueError naming ``--device`` when it is not usable here."""
    if name is None:
        name = default
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"--device = {name!r} is not a device (accepted: cpu, cuda, cuda:N)") from err
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ValueError(f"--device = {name!r}: only cpu and cuda are supported")
    if not torch.cuda.is_available():
        raise ValueError(f"--device = {name!r}, but torch sees no CUDA GPU on this machine (use --device cpu)")
    n = torch.cuda.device_count()
    if dev.index is not None and not 0 <= dev.index < n:
        raise ValueError(f"--device = {name!r}: this machine has {n} CUDA device(s), cuda:0..cuda:{n - 1}")
    return dev
