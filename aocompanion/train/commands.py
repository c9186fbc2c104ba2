"""``aoc train``: train a predictor (dense | lstm) with the adversarial prior on a campaign store.

Runs as is on one CPU or GPU, and data-parallel under ``torchrun`` with no change
(see :mod:`aocompanion.train.trainer`).
"""

from __future__ import annotations

import argparse
import logging

from aocompanion.train.presets import PRESETS, train_preset

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=("dense", "lstm"), required=True, help="predictor kind")
    parser.add_argument("--data", required=True, help="campaign store (aoc dataset)")
    parser.add_argument("--out", required=True, help="directory for checkpoints and metrics")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                        help="network widths and training length (default: quick)")
    parser.add_argument("--gamma", type=float, default=None, help="adversarial weight (default 5)")
    parser.add_argument("--no-prior", action="store_true", help="no discriminator (gamma 0)")
    parser.add_argument("--prior-real", choices=("input", "target"), default="input",
                        help="what the discriminator calls real: the newest input POL frame (paper, "
                             "default) or the best-fit target slopes")
    parser.add_argument("--skip-from", default=None, metavar="LINEAR_PT",
                        help="a fitted linear MMSE predictor (02_training's linear.pt) as the skip "
                             "connection: the network starts as it and learns a residual")
    parser.add_argument("--epochs", type=int, default=None, help="epochs (default: the preset's)")
    parser.add_argument("--batch-size", type=int, default=None, help="batch per process (default 32)")
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-4)")
    parser.add_argument("--max-steps-per-epoch", type=int, default=None,
                        help="cap optimiser steps per epoch (default: the preset's)")
    parser.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                        help="training arithmetic: bf16 autocast with float32 master weights, fp32, or "
                             "auto (default): bf16 where the CPU/GPU has native bf16 (AMX-BF16, "
                             "AVX512-BF16), else fp32; a resumed run must use its checkpoint's")
    parser.add_argument("--seed", type=int, default=0, help="initialisation and sample-order seed")
    parser.add_argument("--checkpoint-every", type=int, default=200,
                        help="also write last.pt every N steps inside an epoch (0: epoch ends only)")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _datasets(store: str, history: int):
    try:
        from aocompanion.data.samples import TrainingSamples
    except ImportError as err:  # the dataset module is built separately
        raise SystemExit(f"aoc train: cannot import aocompanion.data.samples.TrainingSamples ({err})")
    train = TrainingSamples(store, split="train", history=history)
    val = TrainingSamples(store, split="val", history=history)
    return train, (val if len(val) else None)


def run(args: argparse.Namespace) -> int:
    from aocompanion.train.trainer import TrainConfig, Trainer

    preset = train_preset(args.preset)
    model_cfg = preset.model_config(args.model)
    train, val = _datasets(args.data, model_cfg["history"])
    cfg = TrainConfig(
        kind=args.model,
        model=model_cfg,
        discriminator=preset.discriminator.channels,
        epochs=args.epochs if args.epochs is not None else preset.epochs_for(args.model),
        batch_size=args.batch_size if args.batch_size is not None else preset.batch_size,
        lr=args.lr if args.lr is not None else preset.lr,
        gamma=0.0 if args.no_prior else (args.gamma if args.gamma is not None else preset.gamma),
        prior=not args.no_prior,
        prior_real=args.prior_real,
        seed=args.seed,
        max_steps_per_epoch=(args.max_steps_per_epoch if args.max_steps_per_epoch is not None
                             else preset.max_steps_for(args.model)),
        checkpoint_every=args.checkpoint_every,
        num_workers=args.workers,
        progress=not args.no_progress,
        skip_from=args.skip_from,
        precision=args.precision,
    )
    info = train.describe() if hasattr(train, "describe") else {"store": str(args.data)}
    info["preset"] = args.preset
    trainer = Trainer(cfg, train, val, args.out, device=args.device, data_info=info)
    result = trainer.fit(resume=args.resume)
    if trainer.rank == 0 and result.history:
        last = result.history[-1]
        print(f"{args.model} ({args.preset}, {trainer.precision}): {len(result.history)} epochs, train L1 {last['train_l1']:.4g}, "
              f"val L1 {last['val_l1']:.4g}, best {result.best_val:.4g} -> {args.out}")
    return 0
