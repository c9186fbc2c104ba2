"""Adversarial training of a slope predictor (paper §3, design §4).

Per optimiser step, on a batch of (inputs s [B, 2T, n, n], targets s* [B, 2, n, n]):

1. predictor:  L_P = L1(P(s), s*) + gamma * BCE(D(P(s)), 1)       (Adam on P)
2. discriminator: L_D = BCE(D(s_new), 1) + BCE(D(P(s).detach()), 0)  (Adam on D)

where s_new is the newest input POL frame of each sample (the "real" slopes the prior makes
the outputs resemble; ``prior_real='target'`` uses the targets s* instead). ``L1`` is the paper's vector 1-norm (sum over the valid slopes of a
sample, averaged over the batch) by default, or the mean over valid slopes
(``l1_reduction='mean'``); note that the choice sets the relative weight of gamma
**(decision: 'sum', the paper's formula)**. ``prior=False`` (``--no-prior``) drops D
entirely (gamma 0).

Data: any ``torch.utils.data.Dataset`` yielding ``(inputs [2T, n, n], target [2, n, n])``
float32 tensors, already normalised, with channel ``2k + a`` = axis a of frame k (oldest
first); the ConvLSTM sees ``inputs.view(T, 2, n, n)``.

Determinism and resume: the epoch's sample order is a pure function of (seed, epoch)
(``EpochSampler``), checkpoints store every random state and the position inside the epoch,
and the loader runs in the main process by default, so a run that is killed and resumed from
``last.pt`` reaches bit-identical weights on CPU.

Mixed precision (``precision``): ``"bf16"`` runs the forward passes of the predictor and the
discriminator under ``torch.autocast(dtype=torch.bfloat16)``; the weights, Adam's moments, the
gradients that Adam sees and every loss stay float32 ("fp32 master weights"), so no
GradScaler is needed (bf16 has float32's exponent range). On the CPU the networks and batches
are then also kept channels_last, the layout in which oneDNN runs its bf16 (AMX / AVX512-BF16)
convolutions fastest. ``"fp32"`` is the trainer as it was before mixed precision, contiguous
layout included, so it reproduces earlier fp32 checkpoints bit for bit. ``"auto"`` (default)
resolves to bf16 where the hardware has native bf16 arithmetic (:func:`native_bf16`), else
fp32; the checkpoint records the resolved precision and a resume in another one is refused
(bf16 and fp32 runs of the same seed diverge in the last bits from the first step). The
validation L1 (:meth:`Trainer.evaluate`) is always computed in float32, i.e. it is the L1 of
the float32 weights as a controller runs them.

Scale-out: under ``torchrun`` (``WORLD_SIZE > 1``) the process group is initialised (gloo on
CPU, nccl on CUDA), the predictor and the discriminator are wrapped in
``DistributedDataParallel``, each rank reads its shard of every epoch's permutation, metrics
are all-reduced and only rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn import functional as F
from torch.utils.data import DataLoader, Dataset, Sampler

from aocompanion.artefacts.checksum import content_digest
from aocompanion.artefacts.machine import native_bf16
from aocompanion.artefacts.provenance import git_head
from aocompanion.control.linear import LinearPredictor
from aocompanion.models import MODEL_KINDS, build_predictor
from aocompanion.models.discriminator import Discriminator, DiscriminatorConfig
from aocompanion.train.checkpoint import (
    CheckpointError,
    load_checkpoint,
    non_finite_count,
    rng_state,
    set_rng_state,
)
from aocompanion.train.mirror import MirrorMetric
from aocompanion.train.run import TrainingRun, write_metrics_csv

log = logging.getLogger(__name__)

PRIOR_REAL = ("input", "target")
PRECISIONS = ("fp32", "bf16", "auto")
LOSSES = ("l1", "modal-mse")
# how a run ended (TrainResult.ended_by, the checkpoint's "ended_by"): "plateau" (no improvement
# of min_improvement over patience evaluations after the last learning-rate decay), "passes"
# (max_passes over the training split), "epochs" (the epoch cap), None while it runs or when it
# was stopped from outside
ENDINGS = ("plateau", "passes", "epochs")
METRIC_COLUMNS = ("epoch", "samples_seen", "lr", "train_loss", "train_l1", "train_adv", "disc_loss", "disc_acc",
                  "val_l1", "val_mirror_nm", "seconds", "samples_per_s")

# what only a resume needs, left out of best.pt (the selected weights), kept in last.pt
TRAINING_STATE_KEYS = ("discriminator", "opt_p", "opt_d", "rng", "sampler", "partial", "position")

# validation mirror error per guide-star magnitude bin: columns val_mirror_nm_<lo>-<hi>
MIRROR_BIN_EDGES = (8.0, 10.0, 12.0, 14.0, 16.0)


def mirror_bin_columns(rows) -> list[str]:
    """The per-magnitude-bin mirror-error columns (``val_mirror_nm_<lo>-<hi>``) that any of
    ``rows`` holds, faint bins last."""
    return sorted({k for r in rows for k in r if k.startswith("val_mirror_nm_")},
                  key=lambda k: float(k.rsplit("_", 1)[1].split("-")[0]))


class TrainingDiverged(RuntimeError):
    """The loss or the weights became non-finite: training stops, and the last checkpoint
    written before (a good one) is left as it is."""


@dataclass(frozen=True)
class TrainConfig:
    """What to train and how.

    kind : 'dense' or 'lstm'.
    model : predictor architecture as a dict of :class:`DenseConfig` / :class:`LSTMConfig`
        fields (empty: the paper's widths).
    discriminator : discriminator filters per strided convolution.
    epochs : epochs to reach (>= 1); a resumed run continues up to this number.
    batch_size : samples per optimiser step and rank (>= 1; paper 32).
    lr : Adam learning rate of both networks (> 0; paper 1e-4).
    betas : Adam betas, each in [0, 1).
    gamma : weight of the adversarial loss (>= 0; paper 5).
    prior : train with the discriminator; False is ``--no-prior`` (gamma ignored).
    prior_real : what the discriminator learns to call real: ``"input"`` (design §4, the paper:
        the newest input POL frame) or ``"target"`` (the best-fit slopes s* the predictor is
        fitted to). With ``"input"`` the real class carries the WFS noise, so at faint
        magnitudes a prediction that removes the noise is what the discriminator flags as
        fake and the prior pulls against the L1 term; ``"target"`` asks instead for
        predictions that look like noise-free slopes.
    l1_reduction : 'sum' (paper's 1-norm per sample, batch mean) or 'mean' (per slope).
    seed : seeds initialisation and the epochs' sample order.
    max_steps_per_epoch : cap on optimiser steps per epoch (None: the whole training set).
    checkpoint_every : also write last.pt every this many steps inside an epoch (0: only at
        epoch ends), so a kill loses little work.
    num_workers : DataLoader worker processes (0: main process).
    progress : show a tqdm progress bar (rank 0 only).
    skip_from : path of a fitted linear MMSE predictor (``LinearPredictor.save``, structure
        'modal') to use as the model's skip connection (``skip='modal'``, see
        :mod:`aocompanion.models.modal_filter`): the model starts as that predictor and learns a
        residual. ``None``: the skip of ``model`` (the paper's newest frame by default).
    precision : ``"fp32"``, ``"bf16"`` (bf16 autocast of the forward passes, float32 master
        weights and losses; module docstring) or ``"auto"``: bf16 where the device has native
        bf16 arithmetic (:func:`native_bf16`), else fp32. What ``"auto"`` became is
        :attr:`Trainer.precision` and is stored in the checkpoint.
    patience : plateau detection on the selection score (the validation mirror error where the
        trainer has a :class:`~aocompanion.train.mirror.MirrorMetric`, else the validation L1;
        the training L1 without a validation split): after this many epochs without an
        improvement of ``min_improvement``, the learning rate is multiplied by
        ``lr_decay_factor`` while fewer than ``lr_decays`` decays were made, else training stops
        (ended by ``"plateau"``). ``None``: no plateau detection. Counted from the metrics
        history, so a resumed run decays and stops where the uninterrupted one would have.
    loss : the predictor's data term: ``"l1"`` (the paper's) or ``"modal-mse"``, the mean
        square of the mirror-error coefficients (nm², :mod:`aocompanion.train.mirror`; needs a
        mirror metric).
    val_samples : validate on this many samples of the validation split, a fixed random subset
        (seed 0; ``None``: all). The same samples every epoch, so epochs compare paired.
    lr_decays, lr_decay_factor : learning-rate decays on a plateau before stopping (>= 0), and
        the factor of each (in (0, 1)).
    min_improvement : relative improvement of the score that counts, in [0, 1) (0.005: 0.5 %).
    max_passes : stop once this many passes over the training split were seen (ended by
        ``"passes"``; counted in samples, > 0); ``None``: no such budget.
    compile : run the training step's forward passes (predictor and discriminator; their
        backward follows) through ``torch.compile`` (inductor), one static graph per batch
        shape, so a resumed run meets the kernels the uninterrupted one met. It pays where the
        step is many small operations (the ConvLSTM's 20 unrolled cells) and costs a minute or
        two of compilation at the start of every sitting; ``docs/training.md`` gives the
        measured speed-ups. The validation stays eager. Compiled and eager runs differ in the
        last bits, so a run resumes only with the setting it started with.
    """

    kind: str = "dense"
    model: dict = field(default_factory=dict)
    discriminator: tuple[int, ...] = (64, 128, 256, 512)
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 5.0
    prior: bool = True
    prior_real: str = "input"
    l1_reduction: str = "sum"
    seed: int = 0
    max_steps_per_epoch: int | None = None
    checkpoint_every: int = 0
    num_workers: int = 0
    progress: bool = True
    skip_from: str | None = None
    precision: str = "auto"
    patience: int | None = None
    loss: str = "l1"
    val_samples: int | None = None
    lr_decays: int = 0
    lr_decay_factor: float = 0.2
    min_improvement: float = 0.0
    max_passes: float | None = None
    compile: bool = False

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"TrainConfig.kind must be one of {MODEL_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "discriminator", tuple(self.discriminator))
        object.__setattr__(self, "betas", tuple(self.betas))
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"TrainConfig.lr must be a finite number > 0, got {self.lr!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"TrainConfig.betas must be two numbers in [0, 1), got {self.betas!r}")
        if not (self.gamma >= 0 and math.isfinite(self.gamma)):
            raise ValueError(f"TrainConfig.gamma must be a finite number >= 0, got {self.gamma!r}")
        if self.prior_real not in PRIOR_REAL:
            raise ValueError(f"TrainConfig.prior_real must be one of {PRIOR_REAL}, got {self.prior_real!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.l1_reduction not in ("sum", "mean"):
            raise ValueError(f"TrainConfig.l1_reduction must be 'sum' or 'mean', got {self.l1_reduction!r}")
        if self.max_steps_per_epoch is not None and (
                not isinstance(self.max_steps_per_epoch, int) or self.max_steps_per_epoch < 1):
            raise ValueError(f"TrainConfig.max_steps_per_epoch must be None or an integer >= 1, "
                             f"got {self.max_steps_per_epoch!r}")
        for name in ("checkpoint_every", "num_workers"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 0, got {v!r}")
        if self.patience is not None and (not isinstance(self.patience, int) or self.patience < 1):
            raise ValueError(f"TrainConfig.patience must be None or an integer >= 1, got {self.patience!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"TrainConfig.loss must be one of {LOSSES}, got {self.loss!r}")
        if self.val_samples is not None and (not isinstance(self.val_samples, int) or self.val_samples < 1):
            raise ValueError(f"TrainConfig.val_samples must be None or an integer >= 1, got {self.val_samples!r}")
        if not isinstance(self.lr_decays, int) or self.lr_decays < 0:
            raise ValueError(f"TrainConfig.lr_decays must be an integer >= 0, got {self.lr_decays!r}")
        if not (isinstance(self.lr_decay_factor, (int, float)) and 0 < self.lr_decay_factor < 1):
            raise ValueError(f"TrainConfig.lr_decay_factor must be in (0, 1), got {self.lr_decay_factor!r}")
        if not (isinstance(self.min_improvement, (int, float)) and 0 <= self.min_improvement < 1):
            raise ValueError(f"TrainConfig.min_improvement must be in [0, 1), got {self.min_improvement!r}")
        if self.max_passes is not None and not (isinstance(self.max_passes, (int, float))
                                                and 0 < self.max_passes and math.isfinite(self.max_passes)):
            raise ValueError(f"TrainConfig.max_passes must be None or a finite number > 0, got {self.max_passes!r}")
        if not isinstance(self.compile, bool):
            raise ValueError(f"TrainConfig.compile must be True or False, got {self.compile!r}")
        DiscriminatorConfig(channels=self.discriminator)  # validates the filters

    def to_dict(self) -> dict:
        d = asdict(self)
        d["discriminator"] = list(self.discriminator)
        d["betas"] = list(self.betas)
        return d


@dataclass
class TrainResult:
    """Outcome of :meth:`Trainer.fit`: per-epoch metric rows and the checkpoint paths."""
    history: list[dict[str, float]]
    last: Path | None
    best: Path | None
    best_val: float
    stopped_early: bool = False
    ended_by: str | None = None


class EpochSampler(Sampler[int]):
    """Sample order as a pure function of (seed, epoch): resumable without hidden state.

    Epoch e uses ``torch.randperm(n)`` from a generator seeded with ``seed + e``; the
    permutation is padded (by wrapping) to a multiple of ``world`` and rank r takes every
    world-th index from r, as ``DistributedSampler`` does. ``limit`` keeps the first
    ``limit`` indices of the rank's shard (a capped epoch); ``position`` skips the first
    ``position`` of those (resuming inside an epoch).
    """

    def __init__(self, n: int, *, shuffle: bool, seed: int, rank: int = 0, world: int = 1,
                 limit: int | None = None) -> None:
        if n < 1:
            raise ValueError("EpochSampler needs a non-empty data set")
        self.n, self.shuffle, self.seed, self.rank, self.world = n, shuffle, seed, rank, world
        self.limit = limit
        self.epoch = 0
        self.position = 0

    def set_epoch(self, epoch: int, position: int = 0) -> None:
        self.epoch, self.position = int(epoch), int(position)

    def shard_size(self) -> int:
        per_rank = math.ceil(self.n / self.world)
        return per_rank if self.limit is None else min(per_rank, self.limit)

    def _indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = math.ceil(self.n / self.world) * self.world
        order = (order * math.ceil(total / len(order)))[:total]
        return order[self.rank::self.world][: self.shard_size()]

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices()[self.position:])

    def __len__(self) -> int:
        return self.shard_size() - self.position

    def state_dict(self) -> dict[str, int]:
        return {"seed": self.seed, "epoch": self.epoch, "position": self.position}


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``"fp32"`` or ``"bf16"``: ``precision`` with ``"auto"`` decided by :func:`native_bf16`."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if precision == "bf16" and not native_bf16(device):
        log.warning("precision='bf16' on %s without native bf16 arithmetic: it runs, probably slower "
                    "than fp32", device)
    return precision


def _to_memory_format(module: nn.Module, memory_format: torch.memory_format) -> nn.Module:
    """``module`` with its 4-D parameters (convolution weights) in ``memory_format``.

    Buffers keep the default strides: the [1, 1, n, n] output mask and the modal filter's
    modes are no convolution operands, and DDP's buffer broadcast rejects the strides that
    channels_last gives a tensor with a single channel ((n n, 1, n, 1): "contiguous" by
    ``is_contiguous()``, yet seen as overlapping).
    """
    if memory_format == torch.contiguous_format:
        return module
    module.to(memory_format=memory_format)
    for m in module.modules():
        for name, buf in m._buffers.items():
            if buf is not None and buf.dim() == 4:
                m._buffers[name] = buf.clone(memory_format=torch.contiguous_format)
    return module


def _dist_info() -> tuple[bool, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return world > 1, rank, world


class Trainer(TrainingRun):
    """Trains one predictor (and its discriminator) and writes checkpoints and metrics.

    Parameters
    ----------
    config : :class:`TrainConfig`.
    train_data, val_data : datasets of (inputs [2T, n, n], target [2, n, n]); ``val_data``
        may be None (then ``val_l1`` is NaN and best.pt follows the training loss).
    out_dir : where best.pt, last.pt, metrics.csv and metrics.png go.
    mask : bool [n, n] valid subapertures (default: ``train_data.mask``).
    scale_arcsec : normalisation of the data (default: ``train_data.scale_arcsec``); stored
        in the checkpoint so the controller can undo it.
    device : 'cpu' / 'cuda' / None (CUDA when present; the local rank's GPU under torchrun).
    data_info : JSON-able description of the data, stored in the checkpoint; its
        ``campaign_id`` (when present) identifies the campaign, and a resume on data with
        another id is refused unless ``force_data``.
    mirror : the mirror-error metric of the data's system (:class:`MirrorMetric`, in the
        data's normalisation). With it the validation reports the mirror error (pooled, and per
        guide-star magnitude bin where the validation data knows its campaign), and model
        selection and plateau detection use it; required by ``loss="modal-mse"``. Without it
        they use the validation L1.
    """

    resume_keys = TRAINING_STATE_KEYS

    def __init__(self, config: TrainConfig, train_data: Dataset, val_data: Dataset | None,
                 out_dir: str | os.PathLike, mask: torch.Tensor | None = None,
                 scale_arcsec: float | None = None, device: str | torch.device | None = None,
                 data_info: dict | None = None, force_data: bool = False,
                 mirror: MirrorMetric | None = None) -> None:
        self.config = config
        if config.loss == "modal-mse" and mirror is None:
            raise ValueError("TrainConfig.loss = 'modal-mse' needs the system's mirror metric (Trainer(mirror=...), "
                             "MirrorMetric.from_store)")
        self.force_data = bool(force_data)
        self.out_dir = Path(out_dir)
        self.train_data, self.val_data = train_data, val_data
        mask = mask if mask is not None else getattr(train_data, "mask", None)
        scale = scale_arcsec if scale_arcsec is not None else getattr(train_data, "scale_arcsec", None)
        if mask is None or scale is None:
            raise ValueError("Trainer needs mask and scale_arcsec (arguments or dataset attributes)")
        self.mask = torch.as_tensor(mask, dtype=torch.bool).cpu()
        self.scale_arcsec = float(scale)
        if not (self.scale_arcsec > 0 and math.isfinite(self.scale_arcsec)):
            raise ValueError(f"scale_arcsec must be a finite number > 0, got {scale!r}")
        self.history = int(getattr(train_data, "history", config.model.get("history", 20)))
        self.lead = int(getattr(train_data, "lead", 2))
        self.data_info = data_info or {}

        self.distributed, self.rank, self.world = _dist_info()
        if self.distributed and not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() and device != "cpu" else "gloo"
            dist.init_process_group(backend)
        if device is None:
            if torch.cuda.is_available():
                device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if self.distributed else "cuda"
            else:
                device = "cpu"
        self.device = torch.device(device)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self.mirror = mirror.to(self.device) if mirror is not None else None
        # what best.pt and the plateau are judged on: the loop's mirror error where it is known
        self.select_on = "val_mirror_nm" if mirror is not None else "val_l1"
        self.val_subset, self.val_magnitudes = self._validation_subset(val_data)

        sample_x, sample_y = train_data[0]
        n_sub = int(self.mask.shape[-1])
        model_cfg = {"n_sub": n_sub, **config.model}
        model_cfg.setdefault("history", self.history)
        if config.kind == "dense" and sample_x.shape[0] != 2 * model_cfg["history"]:
            raise ValueError(f"the data's inputs have {sample_x.shape[0]} channels but the dense "
                             f"model expects 2 * history = {2 * model_cfg['history']}")
        if tuple(sample_y.shape) != (2, n_sub, n_sub):
            raise ValueError(f"targets must be [2, {n_sub}, {n_sub}], got {list(sample_y.shape)}")

        skip_filter = None
        # what the network's skip connection is, recorded in every checkpoint
        self.skip_info: dict = {"kind": str(model_cfg.get("skip", "last"))}  # "last": the newest frame
        if config.skip_from is not None:
            skip_filter = self._skip_filter(config.skip_from, int(model_cfg["history"]))
            model_cfg.update(skip="modal", modes=int(skip_filter[1].shape[0]))
        torch.manual_seed(config.seed)  # same initial weights on every rank
        self.model = build_predictor(config.kind, model_cfg, mask=self.mask)
        if skip_filter is not None:
            self.model.skip.load_filter(*skip_filter)
        self.precision = resolve_precision(config.precision, self.device)
        # channels_last only with bf16 on the CPU: oneDNN's bf16 convolutions want it, and the
        # fp32 path stays exactly as before (same kernels, same bits as older checkpoints).
        self.memory_format = (torch.channels_last if self.precision == "bf16" and self.device.type == "cpu"
                              else torch.contiguous_format)
        self.model = _to_memory_format(self.model.to(self.device), self.memory_format)
        self.model_config = self.model.config.to_dict()
        self.disc_config = DiscriminatorConfig(channels=config.discriminator, n_sub=n_sub)
        self.disc = (_to_memory_format(Discriminator(self.disc_config).to(self.device), self.memory_format)
                     if config.prior else None)
        self.opt_p = torch.optim.Adam(self.model.parameters(), lr=config.lr, betas=config.betas)
        self.opt_d = (torch.optim.Adam(self.disc.parameters(), lr=config.lr, betas=config.betas)
                      if self.disc is not None else None)
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model_ddp: nn.Module = nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
            self.disc_ddp = (nn.parallel.DistributedDataParallel(self.disc, device_ids=ids)
                             if self.disc is not None else None)
        else:
            self.model_ddp, self.disc_ddp = self.model, self.disc
        # what the training step calls: the modules themselves, or their compiled forms (same
        # parameters). dynamic=False: each batch shape gets its own static graph, so the kernels
        # that run do not depend on the order in which shapes arrive (automatic dynamic shapes
        # would switch to one symbolic graph after the second shape, and a resumed process,
        # meeting the shapes in another order, could run other kernels than the uninterrupted one)
        self.step_model, self.step_disc, self.step_disc_ddp = self.model_ddp, self.disc, self.disc_ddp
        if config.compile:
            self.step_model = torch.compile(self.model_ddp, dynamic=False)
            if self.disc is not None:
                self.step_disc = torch.compile(self.disc, dynamic=False)
                self.step_disc_ddp = (self.step_disc if self.disc_ddp is self.disc
                                      else torch.compile(self.disc_ddp, dynamic=False))

        self.sampler = EpochSampler(len(train_data), shuffle=True, seed=config.seed, rank=self.rank,
                                    world=self.world,
                                    limit=None if config.max_steps_per_epoch is None
                                    else config.max_steps_per_epoch * config.batch_size)
        self.loader = DataLoader(train_data, batch_size=config.batch_size, sampler=self.sampler,
                                 num_workers=config.num_workers,
                                 pin_memory=self.device.type == "cuda", drop_last=False)
        self.n_valid = int(self.mask.sum())

        self.epoch = 0  # epochs completed
        self.step = 0  # optimiser steps done
        self.samples_seen = 0  # training samples consumed, all ranks together
        self.position = 0  # samples of the current epoch consumed on this rank
        self.partial = self._zero_sums()
        self.history_rows: list[dict[str, float]] = []
        self.best_val = math.inf
        head = git_head()
        self.code_commits: list[str] = [head] if head else []
        # one record per fit() call (a sitting): where and from what the run went on
        self.sittings: list[dict[str, Any]] = []

    def _validation_subset(self, data: Dataset | None) -> tuple[list[int] | None, np.ndarray | None]:
        """The validation samples (indices; ``None``: all) and their guide-star magnitudes
        (``None`` where the data does not know its campaign)."""
        if data is None or len(data) == 0:
            return None, None
        n, k = len(data), self.config.val_samples
        idx = (sorted(np.random.default_rng(0).choice(n, size=k, replace=False).tolist())
               if k is not None and k < n else None)
        mags = None
        if hasattr(data, "campaign") and hasattr(data, "sample_index"):
            sim_mag = np.asarray(data.campaign.draw().magnitude, dtype=float)
            order = idx if idx is not None else range(n)
            mags = sim_mag[[data.sample_index(int(i))[0] for i in order]]
        return idx, mags

    def _skip_filter(self, path: str, history: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(modes, taps) of the linear predictor at ``path``, checked against the data."""
        if not Path(path).exists():
            raise FileNotFoundError(f"TrainConfig.skip_from: no linear predictor at {path}")
        lp = LinearPredictor.load(path)

        self.skip_info = {"kind": "linear-mmse", "linear_predictor": str(path),
                          "linear_sha256": content_digest(lp.state_dict())}
        if lp.history != history or lp.lead != self.lead:
            raise ValueError(f"skip_from {path}: the linear predictor has history {lp.history}, lead {lp.lead}; "
                             f"the model and data have history {history}, lead {self.lead}")
        if lp.n_slopes != 2 * int(self.mask.sum()):
            raise ValueError(f"skip_from {path}: {lp.n_slopes} slopes, the data's mask has {2 * int(self.mask.sum())}")
        return lp.map_filter(self.mask)

    # --- the math ------------------------------------------------------------------------
    def _autocast(self) -> contextlib.AbstractContextManager:
        """bf16 autocast of what runs inside it when training in bf16, else nothing."""
        if self.precision != "bf16":
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def _predict(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        if self.config.kind == "lstm":
            b, c, h, w = x.shape
            x = x.reshape(b, c // 2, 2, h, w)
        return net(x)

    def _batch(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A loader batch on the device, in the training memory format."""
        x = x.to(self.device, non_blocking=True).contiguous(memory_format=self.memory_format)
        y = y.to(self.device, non_blocking=True).contiguous(memory_format=self.memory_format)
        return x, y

    def _data_loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The predictor's data term: the paper's L1 or the modal MSE (nm²) of the mirror error."""
        if self.config.loss == "modal-mse":
            return self.mirror.modal_mse(pred - target)
        return self._l1(pred, target)

    def _l1(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        # Outside the mask both are zero (the model masks its output, the data is zero
        # there), so summing over the whole map sums over the valid slopes only.
        per_sample = (pred - target).abs().flatten(1).sum(1)
        if self.config.l1_reduction == "mean":
            per_sample = per_sample / (2 * self.n_valid)
        return per_sample.mean()

    @staticmethod
    def _zero_sums() -> dict[str, float]:
        return {"loss": 0.0, "l1": 0.0, "adv": 0.0, "dloss": 0.0, "dcorrect": 0.0, "n": 0.0, "seconds": 0.0}

    def _train_step(self, x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
        cfg = self.config
        # Forward passes under autocast (bf16: convolutions and matmuls in bf16 on float32
        # master weights); every loss is computed outside it, in float32.
        with self._autocast():
            pred = self._predict(self.step_model, x)
        pred = pred.float()
        data_loss = self._data_loss(pred, y)
        l1 = data_loss if cfg.loss == "l1" else self._l1(pred.detach(), y)
        out = {"loss": float(data_loss.detach()), "l1": float(l1.detach()), "adv": math.nan, "dloss": math.nan,
               "dcorrect": math.nan}
        if self.disc is None:
            loss = data_loss
        else:
            # The predictor's adversarial term goes through the bare module with D's weights
            # frozen: only d adv / d pred is needed, so no gradient for D is computed (nor
            # synchronised across ranks).
            self.disc.requires_grad_(False)
            with self._autocast():
                logits_p = self.step_disc(pred)
            adv = F.binary_cross_entropy_with_logits(logits_p.float(), torch.ones(len(x), device=x.device))
            self.disc.requires_grad_(True)
            loss = data_loss + cfg.gamma * adv
            out["adv"] = float(adv.detach())
        self.opt_p.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_p.step()

        if self.disc is not None:
            real = x[:, -2:] if cfg.prior_real == "input" else y
            fake = pred.detach()
            # One call on [real; fake]: DDP wants one forward per backward, and without
            # batch normalisation this equals two separate calls.
            with self._autocast():
                logits = self.step_disc_ddp(torch.cat([real, fake], dim=0))
            logits = logits.float()
            labels = torch.cat([torch.ones(len(x), device=x.device), torch.zeros(len(x), device=x.device)])
            per = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
            d_loss = per[: len(x)].mean() + per[len(x):].mean()
            self.opt_d.zero_grad(set_to_none=True)
            d_loss.backward()
            self.opt_d.step()
            out["dloss"] = float(d_loss.detach())
            out["dcorrect"] = float(((logits.detach() > 0) == (labels > 0.5)).float().mean())
        return out

    @torch.no_grad()
    def evaluate(self, data: Dataset | None = None) -> float:
        """Mean L1 (the training reduction) of the predictor on ``data`` (default: val).

        Always in float32, whatever the training precision: the L1 of the float32 master
        weights, run as a controller runs them (no autocast), so fp32 and bf16 runs compare
        directly and best.pt is chosen on what will be deployed.
        """
        data = data if data is not None else self.val_data
        if data is None or len(data) == 0:
            return math.nan
        self.model.eval()
        sampler = EpochSampler(len(data), shuffle=False, seed=0, rank=self.rank, world=self.world)
        loader = DataLoader(data, batch_size=max(self.config.batch_size, 64), sampler=sampler,
                            num_workers=self.config.num_workers)
        total = torch.zeros(2, dtype=torch.float64, device=self.device)
        for x, y in loader:
            x, y = x.to(self.device), y.to(self.device)
            total[0] += float(self._l1(self._predict(self.model, x), y)) * len(x)
            total[1] += len(x)
        if self.distributed:
            dist.all_reduce(total)
        self.model.train()
        return float(total[0] / total[1])

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """The validation metrics of an epoch's end, in float32 (as :meth:`evaluate`):
        ``val_l1`` and, with a mirror metric, ``val_mirror_nm`` (root of the mean σ² over the
        validation samples, nm) and ``val_mirror_nm_<lo>-<hi>`` per guide-star magnitude bin
        (:data:`MIRROR_BIN_EDGES`; lo <= mag < hi, the last bin also mag == hi). NaN without a
        validation split."""
        out: dict[str, float] = {"val_l1": math.nan}
        if self.mirror is not None:
            out["val_mirror_nm"] = math.nan
        data = self.val_data
        if data is None or len(data) == 0:
            return out
        if self.val_subset is not None:
            data = torch.utils.data.Subset(data, self.val_subset)
        self.model.eval()
        sampler = EpochSampler(len(data), shuffle=False, seed=0, rank=self.rank, world=self.world)
        loader = DataLoader(data, batch_size=max(self.config.batch_size, 64), sampler=sampler,
                            num_workers=self.config.num_workers)
        l1_sum = torch.zeros(2, dtype=torch.float64, device=self.device)
        var: list[torch.Tensor] = []
        for x, y in loader:
            x, y = x.to(self.device), y.to(self.device)
            pred = self._predict(self.model, x)
            l1_sum[0] += float(self._l1(pred, y)) * len(x)
            l1_sum[1] += len(x)
            if self.mirror is not None:
                var.append(self.mirror.variance_nm2(pred - y).double())
        self.model.train()
        if self.distributed:
            dist.all_reduce(l1_sum)
        out["val_l1"] = float(l1_sum[0] / l1_sum[1])
        if self.mirror is None:
            return out
        v = torch.cat(var)
        if self.distributed:  # every rank's per-sample values, in the sampler's rank order
            parts = [torch.zeros(int(math.ceil(len(data) / self.world)), dtype=v.dtype, device=v.device)
                     for _ in range(self.world)]
            padded = torch.zeros_like(parts[0])
            padded[: len(v)] = v
            dist.all_gather(parts, padded)
            v = torch.stack(parts, 1).reshape(-1)[: len(data)]  # EpochSampler deals i -> rank i % world
        v = v.cpu().numpy()
        out["val_mirror_nm"] = float(np.sqrt(v.mean()))
        if self.val_magnitudes is not None:
            edges = MIRROR_BIN_EDGES
            for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
                m = self.val_magnitudes
                sel = (m >= lo) & ((m < hi) | ((m == hi) & (j == len(edges) - 2)))
                out[f"val_mirror_nm_{lo:g}-{hi:g}"] = float(np.sqrt(v[sel].mean())) if sel.any() else math.nan
        return out

    # --- checkpoints ---------------------------------------------------------------------
    def _payload(self) -> dict[str, Any]:
        return {
            "kind": self.config.kind,
            "model_config": self.model_config,
            "mask": self.mask.clone(),
            "scale_arcsec": self.scale_arcsec,
            "history": int(self.model_config.get("history", self.history)),
            "lead": self.lead,
            "model": self.model.state_dict(),
            "discriminator": self.disc.state_dict() if self.disc is not None else None,
            "discriminator_config": self.disc_config.to_dict(),
            "opt_p": self.opt_p.state_dict(),
            "opt_d": self.opt_d.state_dict() if self.opt_d is not None else None,
            "epoch": self.epoch,
            "step": self.step,
            "samples_seen": self.samples_seen,
            "select_on": self.select_on,
            "ended_by": self.ended_by(),
            "position": self.position,
            "partial": dict(self.partial),
            "rng": rng_state(),
            "sampler": self.sampler.state_dict(),
            "history_rows": [dict(r) for r in self.history_rows],
            "best_val": self.best_val,
            "train_config": self.config.to_dict(),
            "data": self.data_info,
            "world_size": self.world,
            "precision": self.precision,
            "compiled": self.config.compile,
            "skip": dict(self.skip_info),
            # the code of the run's first sitting, and of every sitting (a run resumed after a
            # code change shows it); aoc ship records the first in the manifest
            "code_commit": self.code_commits[0] if self.code_commits else None,
            "code_commits": list(self.code_commits),
            "sittings": [dict(r) for r in self.sittings],
        }

    def _save(self, name: str) -> Path | None:
        path = self.out_dir / name
        bad, total = non_finite_count(self.model.state_dict())
        if bad:  # never replace a good checkpoint with a diverged one
            raise TrainingDiverged(f"training diverged at epoch {self.epoch + 1}, step {self.step}: {bad} of "
                                   f"{total} weights are nan or inf; {path} was not written, the previous "
                                   f"checkpoint in {self.out_dir} is kept")
        super()._save(name)
        if self.distributed:
            dist.barrier()
        return path

    def resume_from(self, path: str | os.PathLike) -> None:
        """Restore the full training state from a checkpoint written by this trainer."""
        ck = load_checkpoint(path, map_location=self.device)
        # compare with defaults filled in, so a checkpoint written before a new optional
        # field (e.g. DenseConfig.skip) still resumes when it means the same architecture
        saved = type(self.model.config)(**ck["model_config"]).to_dict() if ck["kind"] == self.config.kind else None
        if ck["kind"] != self.config.kind or saved != self.model_config:
            raise CheckpointError(f"checkpoint {path} holds a {ck['kind']} model {ck['model_config']}, "
                                  f"not the {self.config.kind} model {self.model_config} being trained; train into "
                                  f"another output directory, or delete {Path(path).parent} to start over")
        if "opt_p" not in ck or "rng" not in ck:
            raise CheckpointError(f"checkpoint {path} has no training state to resume from")
        saved_id = (ck.get("data") or {}).get("campaign_id")
        this_id = self.data_info.get("campaign_id")
        if saved_id and this_id and saved_id != this_id and not self.force_data:
            raise CheckpointError(f"checkpoint {path} was trained on campaign {saved_id} "
                                  f"({(ck.get('data') or {}).get('store')}), this run reads campaign {this_id} "
                                  f"({self.data_info.get('store')}); resume on the same data, or pass --force "
                                  f"to continue on this one")
        if (ck.get("discriminator") is None) != (self.disc is None):
            raise CheckpointError(f"checkpoint {path} was trained with prior="
                                  f"{ck.get('discriminator') is not None}, this run has prior={self.disc is not None}")
        saved_real = (ck.get("train_config") or {}).get("prior_real", "input")
        if self.disc is not None and saved_real != self.config.prior_real:
            raise CheckpointError(f"checkpoint {path} was trained with prior_real={saved_real!r}, "
                                  f"this run has prior_real={self.config.prior_real!r}")
        saved_precision = ck.get("precision", "fp32")  # checkpoints before mixed precision: fp32
        if saved_precision != self.precision:
            raise CheckpointError(f"checkpoint {path} was trained in precision {saved_precision!r}, this run "
                                  f"trains in {self.precision!r} (precision={self.config.precision!r}); a run "
                                  f"resumes only in its own precision: pass --precision {saved_precision}, or "
                                  f"train into another output directory")
        saved_compiled = bool(ck.get("compiled", False))  # checkpoints before the option: eager
        if saved_compiled != self.config.compile:
            fix = "pass --compile" if saved_compiled else "leave out --compile"
            raise CheckpointError(f"checkpoint {path} was trained {'compiled' if saved_compiled else 'eagerly'}, "
                                  f"this run {'compiles' if self.config.compile else 'runs eagerly'}; a run resumes "
                                  f"only the way it started: {fix}, or train into another output directory")
        if int(ck.get("world_size", 1)) != self.world and int(ck.get("position", 0)) != 0:
            raise CheckpointError(f"checkpoint {path} stopped inside an epoch with world size "
                                  f"{ck.get('world_size')}; resume it with the same number of processes")
        self.model.load_state_dict(ck["model"])
        self.opt_p.load_state_dict(ck["opt_p"])
        if self.disc is not None:
            self.disc.load_state_dict(ck["discriminator"])
            self.opt_d.load_state_dict(ck["opt_d"])
        saved_select = ck.get("select_on", "val_l1")
        if saved_select != self.select_on and ck["history_rows"]:
            raise CheckpointError(f"checkpoint {path} selected on {saved_select}, this run on {self.select_on} "
                                  f"(a mirror metric was {'given' if self.mirror is not None else 'not given'}); "
                                  f"resume it the way it was started")
        saved_loss = (ck.get("train_config") or {}).get("loss", "l1")
        if saved_loss != self.config.loss:
            raise CheckpointError(f"checkpoint {path} was trained with loss {saved_loss!r}, this run has "
                                  f"{self.config.loss!r}; pass --loss {saved_loss}, or train into another directory")
        self.epoch, self.step, self.position = int(ck["epoch"]), int(ck["step"]), int(ck["position"])
        # checkpoints before samples were counted: every completed step was a full batch of every rank
        self.samples_seen = int(ck.get("samples_seen", self.step * self.config.batch_size * self.world))
        self.partial = {k: float(v) for k, v in ck["partial"].items()}
        self.history_rows = [dict(r) for r in ck["history_rows"]]
        self.best_val = float(ck["best_val"])
        self.restore_sittings(ck)
        here = self.code_commits
        self.code_commits = list(ck.get("code_commits") or [])
        self.code_commits += [c for c in here if c not in self.code_commits]
        set_rng_state(ck["rng"])
        log.info("resumed %s at epoch %d, step %d, position %d (%s)", path, self.epoch, self.step, self.position,
                 self.precision)

    # --- metrics files -------------------------------------------------------------------
    def _write_metrics(self) -> None:
        if self.rank != 0:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        bins = mirror_bin_columns(self.history_rows)
        write_metrics_csv(self.out_dir / "metrics.csv", self.history_rows, list(METRIC_COLUMNS) + bins)
        loss = "L1" if self.config.loss == "l1" else "modal MSE"
        plot_metrics(self.history_rows, self.out_dir / "metrics.png",
                     title=f"{self.config.kind} predictor ({loss}, {'prior' if self.disc is not None else 'no prior'})")

    # --- the loop ------------------------------------------------------------------------
    def fit(self, resume: bool | str = False, stop_after_steps: int | None = None,
            overwrite: bool = False) -> TrainResult:
        """Train up to ``config.epochs`` epochs.

        resume : True: continue from ``out_dir/last.pt`` (FileNotFoundError when it does not
            exist); ``"if-present"``: continue from it when it exists, else start; False:
            start a new run.
        overwrite : a new run may replace the checkpoints already in ``out_dir``; without it
            a new run into a directory holding any is refused (FileExistsError).
        stop_after_steps : stop (as if killed) once this many optimiser steps are done in
            total, after writing last.pt; for tests of resumption.

        Raises :class:`TrainingDiverged` (writing nothing) when the loss or the weights
        become non-finite.
        """
        cfg = self.config
        last = self.out_dir / "last.pt"
        self.start(resume, overwrite)
        self.model.train()
        if self.disc is not None:
            self.disc.train()
        bar_enabled = cfg.progress and self.rank == 0
        while self.ended_by() is None:
            self._set_lr(self.lr_now())
            self.sampler.set_epoch(self.epoch, self.position)
            steps_left = len(self.loader)
            bar = _progress(steps_left, f"epoch {self.epoch + 1}/{cfg.epochs}", bar_enabled)
            t0 = time.perf_counter() - self.partial["seconds"]
            for x, y in self.loader:
                x, y = self._batch(x, y)
                m = self._train_step(x, y)
                if not (math.isfinite(m["l1"]) and (self.disc is None or math.isfinite(m["adv"]))):
                    if bar is not None:
                        bar.close()
                    raise TrainingDiverged(
                        f"training diverged at epoch {self.epoch + 1}, step {self.step + 1}: the loss is "
                        f"{m['l1'] if not math.isfinite(m['l1']) else m['adv']} (non-finite inputs, or a "
                        f"learning rate too high); nothing was written, the previous checkpoint in "
                        f"{self.out_dir} is kept")
                b = len(x)
                self.step += 1
                self.position += b
                self.samples_seen += b * self.world
                self.partial["n"] += b
                for key in ("loss", "l1", "adv", "dloss", "dcorrect"):
                    self.partial[key] += m[key] * b
                self.partial["seconds"] = time.perf_counter() - t0
                if bar is not None:
                    rate = self.partial["n"] * self.world / max(self.partial["seconds"], 1e-9)
                    post = {cfg.loss: f"{m['loss']:.4g}", "samples/s": f"{rate:.0f}"}
                    if self.disc is not None:
                        post["d_acc"] = f"{m['dcorrect']:.2f}"
                    bar.set_postfix(post, refresh=False)
                    bar.update(1)
                killed = stop_after_steps is not None and self.step >= stop_after_steps
                if killed or (cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0):
                    self._save("last.pt")
                if killed:
                    if bar is not None:
                        bar.close()
                    return TrainResult(self.history_rows, last, self._best_path(), self.best_val, True)
            if bar is not None:
                bar.close()
            self._finish_epoch()
        ended = self.ended_by()
        log.info("training ended by %s after epoch %d (%d samples, %.2f passes); best %s %.5g", ended, self.epoch,
                 self.samples_seen, self.passes(), self.select_on, self.best_val)
        return TrainResult(self.history_rows, last, self._best_path(), self.best_val, ended_by=ended)

    def _sitting_fields(self) -> dict[str, Any]:
        return {"world_size": self.world, "epoch": self.epoch, "samples_seen": self.samples_seen}

    def _finish_epoch(self) -> None:
        sums = torch.tensor([self.partial[k] for k in ("loss", "l1", "adv", "dloss", "dcorrect", "n")],
                            dtype=torch.float64, device=self.device)
        if self.distributed:
            dist.all_reduce(sums)
        loss, l1, adv, dloss, dcorrect, n = sums.tolist()
        seconds = self.partial["seconds"]
        metrics = self.validate()
        val = metrics[self.select_on]
        if self.val_data is not None and not math.isfinite(val):
            raise TrainingDiverged(f"training diverged at epoch {self.epoch + 1}: the validation {self.select_on} is "
                                   f"{val} (non-finite validation data, or diverged weights); nothing was written, "
                                   f"the previous checkpoint in {self.out_dir} is kept")
        row = {
            "epoch": self.epoch + 1,
            "samples_seen": self.samples_seen,
            "lr": self.lr_now(),
            "train_loss": loss / n,
            "train_l1": l1 / n,
            "train_adv": adv / n if self.disc is not None else math.nan,
            "disc_loss": dloss / n if self.disc is not None else math.nan,
            "disc_acc": dcorrect / n if self.disc is not None else math.nan,
            **metrics,
            "seconds": seconds,
            "samples_per_s": n / max(seconds, 1e-9),
        }
        self.history_rows.append(row)
        log.info("epoch %d: %s", row["epoch"], ", ".join(f"{k}={v:.4g}" for k, v in row.items()))
        self.epoch += 1
        self.position = 0
        self.partial = self._zero_sums()
        score = epoch_score(row, self.select_on)
        improved = score < self.best_val
        if improved:
            self.best_val = score
        self.commit_epoch(improved)

    def schedule(self) -> tuple[int, int, bool]:
        """(learning-rate decays made, epochs since the last counted improvement, plateau
        reached), replayed from the metrics history (:func:`plateau_schedule`)."""
        cfg = self.config
        return plateau_schedule([epoch_score(r, self.select_on) for r in self.history_rows], cfg.patience,
                                cfg.min_improvement, cfg.lr_decays)

    def lr_now(self) -> float:
        """The learning rate of the next epoch: the configured one after the plateau decays so far."""
        return self.config.lr * self.config.lr_decay_factor ** self.schedule()[0]

    def _set_lr(self, lr: float) -> None:
        for opt in (self.opt_p, self.opt_d):
            if opt is not None:
                for group in opt.param_groups:
                    group["lr"] = lr

    def passes(self) -> float:
        """Passes over the training split seen so far."""
        return self.samples_seen / len(self.train_data)

    def ended_by(self) -> str | None:
        """Why training is over (:data:`ENDINGS`), or ``None`` while it goes on."""
        if self.schedule()[2]:
            return "plateau"
        if self.config.max_passes is not None and self.passes() >= self.config.max_passes:
            return "passes"
        if self.epoch >= self.config.epochs:
            return "epochs"
        return None

    def epochs_since_best(self) -> int:
        """Completed epochs since the last counted improvement of the score."""
        return self.schedule()[1]

    def stopped_early(self) -> bool:
        """True once the plateau rule stopped training (``ended_by() == "plateau"``)."""
        return self.schedule()[2]

    def _best_path(self) -> Path | None:
        p = self.out_dir / "best.pt"
        return p if p.exists() else None


# The fewest passes over the training split a budget must allow for a run it ends to count as
# converged; a run a smaller budget ended (aoc train --max-passes) did not, as the plateau rule
# had not judged it (zoo.shipped records it, the model cards and aoc models say it).
CONVERGED_PASSES = 8.0


def epoch_score(row: dict[str, float], select_on: str) -> float:
    """An epoch's selection score: its validation ``select_on``, else its training L1."""
    v = row.get(select_on, math.nan)
    return v if math.isfinite(v) else row["train_l1"]


def checkpoint_schedule(ck: dict) -> tuple[int, int, bool]:
    """:func:`plateau_schedule` of a trainer checkpoint (its ``history_rows``, ``select_on`` and
    ``train_config``), replayed as the trainer replays it on resume."""
    tc = ck.get("train_config") or {}
    scores = [epoch_score(r, ck.get("select_on", "val_l1")) for r in ck.get("history_rows") or []]
    return plateau_schedule(scores, tc.get("patience"), tc.get("min_improvement", 0.0), tc.get("lr_decays", 0))


def plateau_schedule(scores: list[float], patience: int | None, min_improvement: float = 0.0,
                     max_decays: int = 0) -> tuple[int, int, bool]:
    """Replay of the plateau rule over per-epoch scores (lower is better).

    An epoch counts as an improvement when its score is below ``(1 - min_improvement)`` times
    the reference, the best score at the last counted improvement (or decay). After
    ``patience`` epochs without one, the learning rate decays if fewer than ``max_decays``
    decays were made (the count restarts, the reference stays), else the plateau is reached.
    Returns (decays, epochs since the last counted improvement or decay, plateau reached).
    ``patience`` None: never a plateau (and no decay).
    """
    decays, since, ref = 0, 0, math.inf
    for score in scores:
        if score < ref * (1.0 - min_improvement) or not math.isfinite(ref):
            ref, since = score, 0
        else:
            since += 1
        if patience is not None and since >= patience:
            if decays >= max_decays:
                return decays, since, True
            decays, since = decays + 1, 0
    return decays, since, False


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from aocompanion.artefacts.progress import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)


def plot_metrics(rows: list[dict[str, float]], path: str | os.PathLike, title: str = "") -> None:
    """Training curves against the training samples seen: the L1 (training and validation,
    normalised slope units), the validation mirror error (nm; pooled and per magnitude bin)
    where it was measured, and the discriminator's accuracy where there is one."""
    if not rows:
        return
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend

    x = [r.get("samples_seen", math.nan) for r in rows]
    xlabel = "training samples seen"
    if not all(math.isfinite(v) for v in x):  # rows of checkpoints before samples were counted
        x, xlabel = [r["epoch"] for r in rows], "epoch"
    has_mirror = any(math.isfinite(r.get("val_mirror_nm", math.nan)) for r in rows)
    has_disc = any(math.isfinite(r.get("disc_acc", math.nan)) for r in rows)
    panels = 1 + has_mirror + has_disc
    fig = Figure(figsize=(4.2 * panels, 3.4))
    axes = list(np.atleast_1d(fig.subplots(1, panels)))
    ax = axes.pop(0)
    ax.plot(x, [r["train_l1"] for r in rows], "o-", ms=3, label="training")
    if any(math.isfinite(r["val_l1"]) for r in rows):
        ax.plot(x, [r["val_l1"] for r in rows], "s-", ms=3, label="validation")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("summed L1 (normalised slope units)")
    ax.set_title("L1 (the paper's loss)", fontsize=9)
    ax.legend(fontsize=8)
    if has_mirror:
        ax = axes.pop(0)
        ax.plot(x, [r["val_mirror_nm"] for r in rows], "k-", lw=2, label="all")
        for k in mirror_bin_columns(rows):
            ax.plot(x, [r.get(k, math.nan) for r in rows], "-", lw=1, label="mag " + k.rsplit("_", 1)[1])
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("validation mirror error (nm RMS)")
        ax.set_title("mirror error (lower is better)", fontsize=9)
        ax.legend(fontsize=7, ncol=2)
    if has_disc:
        ax = axes.pop(0)
        ax.plot(x, [r["disc_acc"] for r in rows], "o-", ms=3, color="C2")
        ax.axhline(0.5, color="grey", ls=":", lw=1)
        ax.set_ylim(0, 1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("discriminator accuracy")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    tmp = Path(path).with_name(Path(path).name + ".tmp.png")
    fig.savefig(tmp, dpi=100, metadata={"Software": None})
    os.replace(tmp, path)
