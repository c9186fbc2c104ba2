"""aocompanion: batched adaptive-optics simulation and neural predictive control.

Companion to Swanson et al., *Closed Loop Predictive Control of Adaptive Optics Systems
with Convolutional Neural Networks*.
"""

from aocompanion.artefacts.provenance import VERSION as __version__


def __getattr__(name: str):
    # lazily, so that ``import aocompanion`` does not import torch
    if name in ("load_predictor", "load_controller"):
        from aocompanion.zoo import shipped

        return getattr(shipped, name)
    raise AttributeError(f"module 'aocompanion' has no attribute {name!r}")
