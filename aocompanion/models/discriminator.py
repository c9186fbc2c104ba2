"""DCGAN-like discriminator for the adversarial prior (paper Fig. "GAN network", design §4)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Architecture of :class:`Discriminator`.

    channels : filters of the four strided convolutions, non-decreasing, each >= 1. The
        paper's text says the last convolution's output is "[512 x 1]": with 16x16 input
        and four halvings (16 -> 8 -> 4 -> 2 -> 1) that is 512 filters at 1x1, hence the
        default (64, 128, 256, 512).
    n_sub : input maps are [2, n_sub, n_sub], n_sub >= 1.
    negative_slope : LeakyReLU slope in [0, 1) (DCGAN: 0.2).
    """

    channels: tuple[int, ...] = (64, 128, 256, 512)
    n_sub: int = 16
    negative_slope: float = 0.2

    def __post_init__(self) -> None:
        ch = tuple(self.channels)
        object.__setattr__(self, "channels", ch)
        if len(ch) < 1 or any((not isinstance(c, int)) or c < 1 for c in ch):
            raise ValueError(f"DiscriminatorConfig.channels must be positive integers, got {ch!r}")
        if any(b < a for a, b in zip(ch, ch[1:])):
            raise ValueError(f"DiscriminatorConfig.channels must be non-decreasing, got {ch!r}")
        if not isinstance(self.n_sub, int) or self.n_sub < 1:
            raise ValueError(f"DiscriminatorConfig.n_sub must be an integer >= 1, got {self.n_sub!r}")
        if not 0.0 <= self.negative_slope < 1.0:
            raise ValueError(
                f"DiscriminatorConfig.negative_slope must be in [0, 1), got {self.negative_slope!r}"
            )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d


def _halved(n: int, times: int) -> int:
    for _ in range(times):
        n = (n - 1) // 2 + 1  # 3x3 conv, stride 2, padding 1
    return n


class Discriminator(nn.Module):
    """[B, 2, n, n] slope maps -> [B] logits.

    Four 3x3 stride-2 convolutions (padding 1, so each halves the resolution) with LeakyReLU,
    then a fully connected layer to one logit. D(x) = sigmoid(logit) is the probability that
    x is a real POL slope map (1) rather than a prediction (0); the sigmoid is left to the
    loss (``BCEWithLogitsLoss``), which is numerically stabler than log(sigmoid(.)). No
    batch normalisation (DCGAN uses it): the real and fake halves are scored in separate
    calls and batch statistics would let D tell them apart by the batch alone.
    """

    def __init__(self, config: DiscriminatorConfig | None = None) -> None:
        super().__init__()
        self.config = config or DiscriminatorConfig()
        cfg = self.config
        layers: list[nn.Module] = []
        c_in = 2
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.LeakyReLU(cfg.negative_slope)]
            c_in = c
        self.features = nn.Sequential(*layers)
        side = _halved(cfg.n_sub, len(cfg.channels))
        self.fc = nn.Linear(c_in * side * side, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.features(x).flatten(1)).squeeze(1)


def discriminator_parameter_count(config: DiscriminatorConfig) -> int:
    """Parameters by formula: 9 * c_in * c + c per conv, then (c_last * side^2 + 1)."""
    total, c_in = 0, 2
    for c in config.channels:
        total += 9 * c_in * c + c
        c_in = c
    side = _halved(config.n_sub, len(config.channels))
    return total + c_in * side * side + 1
