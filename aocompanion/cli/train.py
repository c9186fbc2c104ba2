"""``aoc train``: train a predictor (dense | lstm) with the adversarial prior on a campaign store.

Runs as is on one CPU or GPU, and data-parallel under ``torchrun`` with no change
(see :mod:`aocompanion.train.trainer`).
"""

from __future__ import annotations

import argparse
import logging

from aocompanion.cli.types import (add_preset, add_progress, finite_float, non_negative_int, positive_float, positive_int,
                                   seed, unit_fraction)
from aocompanion.train.presets import PRESETS, train_preset
from aocompanion.train.trainer import LOSSES

log = logging.getLogger(__name__)

RESUME = "--resume"  # Ctrl-C: cli.main prints this command with --resume


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=("dense", "lstm"), default=None,
                        help="predictor kind (required, except with --closed-loop, which takes --init's)")
    parser.add_argument("--data", default=None, help="campaign store (aoc dataset; required, except with --closed-loop)")
    parser.add_argument("--out", required=True, help="directory for checkpoints and metrics")
    add_preset(parser, "quick", "network widths and training length")
    parser.add_argument("--gamma", type=finite_float, default=None, help="adversarial weight (default 5)")
    parser.add_argument("--no-prior", action="store_true", help="no discriminator (gamma 0)")
    parser.add_argument("--prior-real", choices=("input", "target"), default="input",
                        help="what the discriminator calls real: the newest input POL frame (paper, "
                             "default) or the best-fit target slopes")
    parser.add_argument("--skip-from", default=None, metavar="LINEAR_PT",
                        help="a fitted linear MMSE predictor (02_training's linear.pt) as the skip "
                             "connection: the network starts as it and learns a residual; required by "
                             "the presets built on it (quick, smoke) unless --paper-skip")
    parser.add_argument("--paper-skip", action="store_true",
                        help="the paper's skip (the newest input frame) even where the preset builds on "
                             "the linear predictor")
    parser.add_argument("--epochs", type=positive_int, default=None, help="epochs (default: the preset's)")
    parser.add_argument("--batch-size", type=positive_int, default=None, help="batch per process (default 32)")
    parser.add_argument("--lr", type=positive_float, default=None, help="Adam learning rate (default 1e-4)")
    parser.add_argument("--max-steps-per-epoch", type=positive_int, default=None,
                        help="cap optimiser steps per epoch (default: the preset's)")
    parser.add_argument("--loss", choices=LOSSES, default="l1",
                        help="the predictor's data term: l1 (the paper's, default) or modal-mse, the mean "
                             "square of the mirror-error coefficients in the phase-orthogonal modal basis "
                             "(nm^2): the error the loop scores")
    parser.add_argument("--patience", type=positive_int, default=None,
                        help="plateau: epochs without an improvement of --min-improvement of the validation "
                             "mirror error before the learning rate decays or, after --lr-decays decays, "
                             "training stops (default: the preset's; quick and smoke train all epochs)")
    parser.add_argument("--lr-decays", type=non_negative_int, default=None,
                        help="learning-rate decays (x0.2 each) on a plateau before stopping (default: the preset's)")
    parser.add_argument("--min-improvement", type=unit_fraction, default=None,
                        help="relative improvement that counts, in [0, 1), e.g. 0.005 (default: the preset's)")
    parser.add_argument("--max-passes", type=positive_float, default=None,
                        help="stop after this many passes over the training split (default: the preset's)")
    parser.add_argument("--val-samples", type=positive_int, default=None,
                        help="validate on a fixed random subset of this many samples (default: the preset's; "
                             "all where it sets none)")
    parser.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                        help="training arithmetic: bf16 autocast with float32 master weights, fp32, or "
                             "auto (default): bf16 where the CPU/GPU has native bf16 (AMX-BF16, "
                             "AVX512-BF16), else fp32; a resumed run must use its checkpoint's")
    parser.add_argument("--compile", action="store_true",
                        help="compile the training step with torch.compile (a minute or two at the start; "
                             "pays for the ConvLSTM, see docs/training.md); a resumed run must use its checkpoint's")
    parser.add_argument("--seed", type=seed, default=0, help="initialisation and sample-order seed")
    parser.add_argument("--checkpoint-every", type=non_negative_int, default=200,
                        help="also write last.pt every N steps inside an epoch (0: epoch ends only)")
    parser.add_argument("--workers", type=non_negative_int, default=0, help="DataLoader worker processes")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument("--resume", action="store_true", help="continue the run in OUT (OUT/last.pt must exist)")
    resume.add_argument("--resume-if-present", action="store_true",
                        help="continue the run in OUT if there is one, else start one (for scripts)")
    resume.add_argument("--overwrite", action="store_true", help="start a new run, replacing the one in OUT")
    parser.add_argument("--force", action="store_true",
                        help="resume even though --data is another campaign than the run was trained on")
    add_progress(parser)
    cl = parser.add_argument_group("closed-loop fine-tuning (back-propagation through the simulated loop)")
    cl.add_argument("--closed-loop", action="store_true",
                    help="fine-tune --init in closed loop, back-propagating the residual through the simulator")
    cl.add_argument("--init", default=None, metavar="CHECKPOINT", help="what to fine-tune: a trained network (checkpoint or training directory) or a fitted "
                         "linear predictor file (aoc fit-linear's linear.pt)")
    cl.add_argument("--frames", type=positive_int, default=20, help="differentiated frames per update (K)")
    cl.add_argument("--settle-frames", type=non_negative_int, default=10,
                    help="the network's own frames before each window, without gradient")
    cl.add_argument("--updates-per-epoch", type=positive_int, default=20, help="updates per epoch")
    cl.add_argument("--sims", type=positive_int, default=4, help="simulations per update")
    cl.add_argument("--command-penalty", type=finite_float, default=0.0, help="weight of the mean squared command (per nm^2)")
    cl.add_argument("--val-sims", type=positive_int, default=8, help="held-out closed loops scored after every epoch")
    cl.add_argument("--switch-frame", type=positive_int, default=100,
                    help="frames of the POL integrator before the network takes over (paper: 100)")
    cl.add_argument("--val-steps", type=positive_int, default=300, help="frames of each validation loop")


def _datasets(store: str, history: int):
    from aocompanion.data.samples import TrainingSamples

    train = TrainingSamples(store, split="train", history=history)
    val = TrainingSamples(store, split="val", history=history)
    return train, (val if len(val) else None)


def _closed_loop(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aocompanion.train.closed_loop import ClosedLoopConfig, ClosedLoopTrainer

    if not args.init:
        raise ValueError("--closed-loop needs --init CHECKPOINT: the trained network or linear predictor to fine-tune")
    if not Path(args.init).exists():
        raise FileNotFoundError(f"--init {args.init}: no checkpoint there")
    if args.command_penalty < 0:
        raise ValueError(f"--command-penalty = {args.command_penalty} must be >= 0")
    cfg = ClosedLoopConfig(frames=args.frames, settle_frames=args.settle_frames, batch=args.sims,
                           updates_per_epoch=args.updates_per_epoch, epochs=args.epochs or 5,
                           lr=args.lr or 1e-5, command_penalty=args.command_penalty, seed=args.seed + 1,
                           val_sims=args.val_sims, switch_frame=args.switch_frame, val_steps=args.val_steps)
    trainer = ClosedLoopTrainer(cfg, args.init, args.out, progress=args.progress)
    rows = trainer.fit(resume=True if args.resume else ("if-present" if args.resume_if_present else False),
                       overwrite=args.overwrite)
    print(f"closed-loop fine-tune of {args.init}: validation K Strehl "
          + " -> ".join(f"{r['val_strehl_k']:.4f}" for r in rows) + f" (best {trainer.best_val:.4f}) -> {args.out}")
    return 0


def _mirror(store: str, train):
    """The mirror-error metric of the system the campaign was simulated with (validation,
    model selection, ``--loss modal-mse``)."""
    from aocompanion.train.mirror import MirrorMetric

    return MirrorMetric.from_store(store, train.mask, train.scale_arcsec)


# the options of one mode only: given to the other mode, they are refused by name
OPEN_LOOP_ONLY = ("model", "data", "preset", "gamma", "no_prior", "prior_real", "skip_from", "paper_skip", "batch_size",
                  "max_steps_per_epoch", "loss", "patience", "lr_decays", "min_improvement", "max_passes",
                  "val_samples", "precision", "compile", "checkpoint_every", "workers", "force")
CLOSED_LOOP_ONLY = ("init", "frames", "settle_frames", "updates_per_epoch", "sims", "command_penalty", "val_sims",
                    "switch_frame", "val_steps")


def _refuse_other_mode(args: argparse.Namespace) -> None:
    """ValueError naming the options given (set to other than their defaults) that the chosen
    mode does not use: silently ignored, they would make a run that is not the one asked for."""
    parser = argparse.ArgumentParser(add_help=False)
    add_arguments(parser)
    defaults = {a.dest: a.default for a in parser._actions}
    foreign = OPEN_LOOP_ONLY if args.closed_loop else CLOSED_LOOP_ONLY
    given = ["--" + n.replace("_", "-") for n in foreign if getattr(args, n, None) != defaults.get(n)]
    if given:
        mode = "--closed-loop fine-tuning" if args.closed_loop else "open-loop training (no --closed-loop)"
        other = "open-loop training" if args.closed_loop else "--closed-loop"
        raise ValueError(f"{', '.join(given)} {'does' if len(given) == 1 else 'do'} not apply to {mode}: "
                         f"{'it is an option' if len(given) == 1 else 'they are options'} of {other}; drop "
                         f"{'it' if len(given) == 1 else 'them'}")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aocompanion.artefacts.outputs import check_output_dir
    from aocompanion.data.store import campaign_id
    from aocompanion.sim.device import resolve_device
    from aocompanion.train.trainer import TrainConfig, Trainer

    resolve_device(args.device, default="auto")  # a clear error now, not inside the first batch
    _refuse_other_mode(args)
    check_output_dir(args.out, option="--out")  # checkpoints go there: known writable before any work
    if args.closed_loop:
        return _closed_loop(args)
    for flag, value in (("--model", args.model), ("--data", args.data)):
        if value is None:
            raise ValueError(f"{flag} is required (except with --closed-loop)")
    preset = train_preset(args.preset)
    if args.skip_from and args.paper_skip:
        raise ValueError("--skip-from and --paper-skip exclude each other")
    if preset.linear_skip and not args.skip_from and not args.paper_skip:
        raise ValueError(f"--preset {args.preset} builds its networks on the linear MMSE predictor: pass "
                         f"--skip-from LINEAR_PT (fit one with aoc fit-linear), or --paper-skip for the paper's "
                         f"newest-frame skip")
    if not Path(args.data).exists():
        raise FileNotFoundError(f"--data {args.data}: no campaign store there (make one with aoc dataset)")
    if args.skip_from and not Path(args.skip_from).is_file():
        raise FileNotFoundError(f"--skip-from {args.skip_from}: no linear predictor there (aoc fit-linear)")
    out = Path(args.out)
    held = [n for n in ("last.pt", "best.pt", "metrics.csv") if (out / n).exists()]
    if held and not (args.resume or args.resume_if_present or args.overwrite):
        raise FileExistsError(f"--out {out} already holds a training run ({', '.join(held)}); pass --resume to "
                              f"continue it, --overwrite to replace it, or another --out")
    if args.resume and not (out / "last.pt").exists():
        raise FileNotFoundError(f"--resume: {out / 'last.pt'} does not exist, there is no run to resume; "
                                f"drop --resume to start a new one")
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
        progress=args.progress,
        skip_from=args.skip_from,
        precision=args.precision,
        patience=args.patience if args.patience is not None else preset.patience,
        loss=args.loss,
        val_samples=args.val_samples if args.val_samples is not None else preset.val_samples,
        lr_decays=args.lr_decays if args.lr_decays is not None else preset.lr_decays,
        min_improvement=args.min_improvement if args.min_improvement is not None else preset.min_improvement,
        max_passes=args.max_passes if args.max_passes is not None else preset.max_passes_for(args.model),
        compile=args.compile,
    )
    info = train.describe() if hasattr(train, "describe") else {"store": str(args.data)}
    info["preset"] = args.preset
    info["campaign_id"] = campaign_id(args.data)
    mirror = _mirror(args.data, train)
    trainer = Trainer(cfg, train, val, args.out, device=args.device, data_info=info, force_data=args.force,
                      mirror=mirror)
    result = trainer.fit(resume=True if args.resume else ("if-present" if args.resume_if_present else False),
                         overwrite=args.overwrite)
    if trainer.rank == 0 and result.history:
        last = result.history[-1]
        print(f"{args.model} ({args.preset}, {trainer.precision}, loss {cfg.loss}): {len(result.history)} epochs, "
              f"{trainer.samples_seen} samples ({trainer.passes():.2f} passes), ended by {result.ended_by or 'interruption'}; "
              f"val mirror error {last['val_mirror_nm']:.4g} nm, best {result.best_val:.4g} nm -> {args.out}")
    return 0
