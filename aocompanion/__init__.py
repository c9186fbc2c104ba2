"""aocompanion: batched adaptive-optics simulation and neural predictive control.

Companion to Swanson et al., *Closed Loop Predictive Control of Adaptive Optics Systems
with Convolutional Neural Networks*.
"""

__version__ = "0.1.0"
