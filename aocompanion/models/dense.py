"""Densely connected predictive CNN (paper Fig. "dense network", design §4).

The network sees the last ``T`` POL slope frames stacked as channels and predicts the
best-fit slopes two frames after the newest one. It knows nothing about AO: inputs and
outputs are normalised 2-channel maps on a ``[n_sub, n_sub]`` grid.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from aocompanion.models.modal_filter import ModalFilter, check_modal_skip

SKIPS = ("last", "linear", "modal")


@dataclass(frozen=True)
class DenseConfig:
    """Architecture of :class:`DenseCNN`.

    history : number of input frames T (paper: 20), >= 1.
    width : filters of every 3x3 convolution, i.e. the growth rate (paper: 32), >= 1.
    blocks : densely connected blocks (paper: 3), >= 1.
    layers : convolutional layers per block (paper: 5), >= 1.
    n_sub : subapertures across the maps (paper: 16), >= 1.
    skip : ``"last"`` (paper): the newest input frame is added to the output; ``"linear"``:
        a learned 1×1 convolution of all input frames (a temporal linear filter shared by the
        subapertures, initialised to the newest frame) is added instead — it lets a small
        network average noise over the history without learning to cancel the newest frame;
        ``"modal"``: a fixed per-mode temporal filter of all input frames
        (:class:`~aocompanion.models.modal_filter.ModalFilter`, loaded from a fitted linear MMSE
        predictor) is added, so the network starts as that predictor and learns a residual.
    modes : spatial modes K of the ``"modal"`` skip (>= 1 then; 0 otherwise).
    """

    history: int = 20
    width: int = 32
    blocks: int = 3
    layers: int = 5
    n_sub: int = 16
    skip: str = "last"
    modes: int = 0

    def __post_init__(self) -> None:
        if self.skip not in SKIPS:
            raise ValueError(f"DenseConfig.skip must be one of {SKIPS}, got {self.skip!r}")
        check_modal_skip("DenseConfig", self.skip, self.modes)
        for name in ("history", "width", "blocks", "layers", "n_sub"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"DenseConfig.{name} must be an integer >= 1, got {value!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class _DenseBlock(nn.Module):
    """``layers`` 3x3 conv + PReLU layers; layer i sees the block input and all earlier outputs.

    Returns the concatenation ``[input, out_1, ..., out_L]`` (``c_in + L * width`` channels),
    as in DenseNet, so that the next stage sees every feature of the block.
    """

    def __init__(self, c_in: int, width: int, layers: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList(
            nn.Conv2d(c_in + i * width, width, kernel_size=3, padding=1) for i in range(layers)
        )
        # One learned alpha per layer, as the paper's PReLU definition (alpha_i per layer i).
        self.acts = nn.ModuleList(nn.PReLU() for _ in range(layers))
        self.c_out = c_in + layers * width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = x
        for conv, act in zip(self.convs, self.acts):
            features = torch.cat([features, act(conv(features))], dim=1)
        return features


class DenseCNN(nn.Module):
    """Dense predictive CNN: ``[B, 2T, n, n]`` normalised slope maps -> ``[B, 2, n, n]``.

    Input channel layout: frame-major, oldest first, each frame as (x, y), i.e. channels
    ``2k`` and ``2k + 1`` hold frame ``k`` and the last two channels hold the newest frame.

    Architecture (paper §2, design §4): ``blocks`` densely connected blocks of ``layers`` 3x3
    convolutions with ``width`` filters and a PReLU each; every layer's output is
    concatenated to the inputs of all later layers of its block. Between blocks a 1x1
    convolution + PReLU (a DenseNet "transition", not in the paper's figure) compresses the
    block's concatenated output back to ``width`` channels, so the channel count does not
    grow across blocks. A final 1x1 convolution maps the last block's concatenation to the
    2 slope channels. Skip connection: the newest input frame is added to that output, so
    the network learns the change over the two-frame servo lag. The result is multiplied by
    the valid-subaperture ``mask`` (a buffer; all ones unless given) so that invalid
    subapertures are exactly zero.
    """

    def __init__(self, config: DenseConfig | None = None, mask: torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config or DenseConfig()
        cfg = self.config
        stages: list[nn.Module] = []
        c = 2 * cfg.history
        for b in range(cfg.blocks):
            block = _DenseBlock(c, cfg.width, cfg.layers)
            stages.append(block)
            c = block.c_out
            if b < cfg.blocks - 1:
                stages.append(nn.Sequential(nn.Conv2d(c, cfg.width, kernel_size=1), nn.PReLU()))
                c = cfg.width
        self.body = nn.Sequential(*stages)
        self.head = nn.Conv2d(c, 2, kernel_size=1)
        # Start as "predict the last frame" so early training (and the closed loop before
        # any training) behaves like a plain POL reconstructor rather than random noise.
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.skip = None
        if cfg.skip == "linear":
            self.skip = nn.Conv2d(2 * cfg.history, 2, kernel_size=1, bias=False)
            with torch.no_grad():
                self.skip.weight.zero_()
                self.skip.weight[0, -2] = 1.0
                self.skip.weight[1, -1] = 1.0
        elif cfg.skip == "modal":
            self.skip = ModalFilter(cfg.modes, cfg.history, cfg.n_sub)
        if mask is None:
            mask = torch.ones(cfg.n_sub, cfg.n_sub, dtype=torch.bool)
        if tuple(mask.shape) != (cfg.n_sub, cfg.n_sub):
            raise ValueError(f"mask must be [{cfg.n_sub}, {cfg.n_sub}], got {list(mask.shape)}")
        self.register_buffer("mask", mask.to(torch.float32).reshape(1, 1, cfg.n_sub, cfg.n_sub))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, 2T, n, n] normalised POL slope maps -> [B, 2, n, n] predicted best-fit maps."""
        if self.skip is None:
            last = x[:, -2:]
        elif self.config.skip == "modal":
            last = self.skip(x.reshape(x.shape[0], -1, 2, *x.shape[-2:]))
        else:
            last = self.skip(x)
        return (self.head(self.body(x)) + last) * self.mask


def dense_parameter_count(config: DenseConfig) -> int:
    """Parameter count implied by the architecture, by formula (independent of torch).

    3x3 layer with c_in inputs: 9 * c_in * w weights + w biases + 1 PReLU alpha.
    Transition 1x1: c * w + w + 1.  Head 1x1: 2 * c + 2.
    """
    w, L = config.width, config.layers
    total = 0
    c = 2 * config.history
    for b in range(config.blocks):
        for i in range(L):
            total += 9 * (c + i * w) * w + w + 1
        c = c + L * w
        if b < config.blocks - 1:
            total += c * w + w + 1
            c = w
    skip = 2 * 2 * config.history if config.skip == "linear" else 0
    return total + 2 * c + 2 + skip


def dense_flops(config: DenseConfig) -> int:
    """Floating-point operations of one batch-1 forward pass (2 per multiply-add; biases,
    activations and concatenations, all O(channels * pixels), are ignored)."""
    w, L = config.width, config.layers
    px = config.n_sub**2
    macs = 0
    c = 2 * config.history
    for b in range(config.blocks):
        for i in range(L):
            macs += 9 * (c + i * w) * w * px
        c = c + L * w
        if b < config.blocks - 1:
            macs += c * w * px
            c = w
    macs += 2 * c * px
    return 2 * macs
