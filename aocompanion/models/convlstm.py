"""Convolutional LSTM predictor (paper Fig. "LSTM network", design §4).

Frames are fed one at a time with carried state, so the prediction at frame t depends only
on frames <= t (causal). Two interfaces give the same numbers, because the sequence one is
literally a loop over the streaming one:

* ``forward(x [B, T, 2, n, n])`` for training, back-propagating through all T frames;
* ``step(frame [B, 2, n, n], state) -> (prediction, state)`` for the closed loop.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from aocompanion.models.history import push_history
from aocompanion.models.modal_filter import ModalFilter, check_modal_skip

State = tuple[torch.Tensor, ...]
"""(h_enc, c_enc, h_pred, c_pred), each [B, channels, n, n]; with the modal skip also the
frame history of ``push_history``, [B, history, 2, n, n] (oldest first; [B, 0, ...] in the zero
state)."""


@dataclass(frozen=True)
class LSTMConfig:
    """Architecture of :class:`ConvLSTMPredictor`.

    encoder : hidden channels of the encoder ConvLSTM (paper: 128), >= 1.
    predictor : hidden channels of the predictor ConvLSTM (paper: 2, the slope channels
        themselves), >= 1.
    kernel : odd convolution kernel size of both layers (paper: 3), 1..7.
    n_sub : subapertures across the maps (paper: 16), >= 1.
    history : frames per training sequence (paper: 20); the model itself accepts any
        length, this is stored so controllers and data loaders agree on it.
    skip : ``"last"`` (paper): the newest input frame is added to the head's output;
        ``"modal"``: a fixed per-mode temporal filter of the last ``history`` frames
        (:class:`~aocompanion.models.modal_filter.ModalFilter`, loaded from a fitted linear
        MMSE predictor) is added instead, so the model starts as that predictor.
    modes : spatial modes K of the ``"modal"`` skip (>= 1 then; 0 otherwise).
    """

    encoder: int = 128
    predictor: int = 2
    kernel: int = 3
    n_sub: int = 16
    history: int = 20
    skip: str = "last"
    modes: int = 0

    def __post_init__(self) -> None:
        if self.skip not in ("last", "modal"):
            raise ValueError(f"LSTMConfig.skip must be 'last' or 'modal', got {self.skip!r}")
        check_modal_skip("LSTMConfig", self.skip, self.modes)
        for name in ("encoder", "predictor", "n_sub", "history"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LSTMConfig.{name} must be an integer >= 1, got {value!r}")
        if self.kernel not in (1, 3, 5, 7):
            raise ValueError(f"LSTMConfig.kernel must be one of 1, 3, 5, 7, got {self.kernel!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell (Shi et al. 2015, without the peephole terms).

    gates = conv_k([x, h]) -> (i, f, o, g);  c' = sigmoid(f) c + sigmoid(i) tanh(g);
    h' = sigmoid(o) tanh(c').  x: [B, c_in, n, n]; h, c: [B, hidden, n, n].
    """

    def __init__(self, c_in: int, hidden: int, kernel: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.conv = nn.Conv2d(c_in + hidden, 4 * hidden, kernel_size=kernel, padding=kernel // 2)
        # Forget-gate bias +1: the usual LSTM initialisation that keeps memory at the start.
        with torch.no_grad():
            self.conv.bias[hidden : 2 * hidden].fill_(1.0)

    def forward(
        self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        gates = self.conv(torch.cat([x, h], dim=1))
        i, f, o, g = torch.chunk(gates, 4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


class ConvLSTMPredictor(nn.Module):
    """Encoder ConvLSTM -> predictor ConvLSTM -> 1x1 head, plus a skip from the input frame.

    Per frame: ``h_e = Enc(frame, state_e)``, ``h_p = Pred(h_e, state_p)``,
    ``prediction = (frame + head(h_p)) * mask`` (with the modal skip, ``frame`` is replaced by
    the modal filter of the last ``history`` frames). The predictor layer's hidden state is the
    paper's "predicted slopes" when ``predictor == 2``; the 1x1 head (2 -> 2 channels for the
    paper widths, 4*2+2 parameters) is added because an LSTM's output o * tanh(c) is bounded
    to (-1, 1) and the predicted change of normalised slopes need not be. With the modal skip
    the head starts at zero, so an untrained model is the linear predictor; with the paper's
    skip it keeps PyTorch's default initialisation.
    Inputs/outputs: normalised 2-channel slope maps, [B, 2, n, n].
    """

    def __init__(self, config: LSTMConfig | None = None, mask: torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config or LSTMConfig()
        cfg = self.config
        self.encoder = ConvLSTMCell(2, cfg.encoder, cfg.kernel)
        self.predictor = ConvLSTMCell(cfg.encoder, cfg.predictor, cfg.kernel)
        self.head = nn.Conv2d(cfg.predictor, 2, kernel_size=1)
        if cfg.skip == "modal":
            # Zero head: the untrained model is the linear predictor it was loaded from. The
            # paper-skip model keeps the default initialisation: a zero head holds back the
            # gradient into both ConvLSTM layers at the start (in the trainer's plane-wave test
            # the L1 then fell 7.6x instead of >= 10x in the same 200 steps).
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        self.skip = ModalFilter(cfg.modes, cfg.history, cfg.n_sub) if cfg.skip == "modal" else None
        if mask is None:
            mask = torch.ones(cfg.n_sub, cfg.n_sub, dtype=torch.bool)
        if tuple(mask.shape) != (cfg.n_sub, cfg.n_sub):
            raise ValueError(f"mask must be [{cfg.n_sub}, {cfg.n_sub}], got {list(mask.shape)}")
        self.register_buffer("mask", mask.to(torch.float32).reshape(1, 1, cfg.n_sub, cfg.n_sub))

    def initial_state(
        self, batch: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
    ) -> State:
        """Zero state for ``batch`` independent sequences."""
        n = self.config.n_sub
        device = device if device is not None else self.mask.device
        ze = torch.zeros(batch, self.config.encoder, n, n, device=device, dtype=dtype)
        zp = torch.zeros(batch, self.config.predictor, n, n, device=device, dtype=dtype)
        if self.skip is None:
            return (ze, ze.clone(), zp, zp.clone())
        return (ze, ze.clone(), zp, zp.clone(), torch.zeros(batch, 0, 2, n, n, device=device, dtype=dtype))

    def step(self, frame: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """One frame: frame [B, 2, n, n] + state -> (prediction [B, 2, n, n], new state)."""
        h_e, c_e, h_p, c_p = state[:4]
        h_e, c_e = self.encoder(frame, h_e, c_e)
        h_p, c_p = self.predictor(h_e, h_p, c_p)
        if self.skip is None:
            return (frame + self.head(h_p)) * self.mask, (h_e, c_e, h_p, c_p)
        # an empty buffer is the zero state: the first frame then pads the whole history
        window = push_history(state[4] if state[4].shape[1] else None, frame, self.config.history)
        prediction = (self.skip(window) + self.head(h_p)) * self.mask
        return prediction, (h_e, c_e, h_p, c_p, window)

    def forward(self, x: torch.Tensor, return_all: bool = False) -> torch.Tensor:
        """x: [B, T, 2, n, n] oldest first, from a zero state.

        Returns the prediction made after the last frame, [B, 2, n, n], or with
        ``return_all`` the prediction after every frame, [B, T, 2, n, n].
        """
        if x.dim() != 5 or x.shape[2] != 2:
            raise ValueError(f"expected x of shape [B, T, 2, n, n], got {list(x.shape)}")
        state = self.initial_state(x.shape[0], x.device, x.dtype)
        outputs = []
        prediction = x.new_zeros(x.shape[0], 2, *x.shape[-2:])
        for t in range(x.shape[1]):
            prediction, state = self.step(x[:, t], state)
            if return_all:
                outputs.append(prediction)
        return torch.stack(outputs, dim=1) if return_all else prediction


def lstm_parameter_count(config: LSTMConfig) -> int:
    """Parameters implied by the architecture, by formula.

    ConvLSTM cell: k^2 * (c_in + h) * 4h weights + 4h biases. Head: 2 * h_p + 2.
    """
    k2, e, p = config.kernel**2, config.encoder, config.predictor
    return (k2 * (2 + e) * 4 * e + 4 * e) + (k2 * (e + p) * 4 * p + 4 * p) + (2 * p + 2)


def lstm_step_flops(config: LSTMConfig) -> int:
    """FLOPs of one batch-1 step (2 per multiply-add of the convolutions; the O(h * pixels)
    gate non-linearities are ignored)."""
    k2, e, p = config.kernel**2, config.encoder, config.predictor
    px = config.n_sub**2
    macs = k2 * (2 + e) * 4 * e * px + k2 * (e + p) * 4 * p * px + 2 * p * px
    return 2 * macs
