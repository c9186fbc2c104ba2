"""``aoc fit-linear``: fit the linear MMSE predictor on a campaign store.

The baseline of every figure, and on the ``quick`` preset the networks' skip connection
(``aoc train --skip-from``). The same fit as ``notebooks/02_training``: train split for the
statistics, the ridge chosen on the validation split.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from aocompanion.cli.types import add_system
from aocompanion.control.linear import STRUCTURES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="campaign store (aoc dataset)")
    parser.add_argument("--out", required=True, help="output file, e.g. data/quick/models/linear/linear.pt")
    parser.add_argument("--structure", choices=STRUCTURES, default="modal",
                        help="per-mode filters (default; the only one usable as --skip-from) or the full map")
    add_system(parser, help="system configuration the campaign was simulated with")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--spatiotemporal", type=int, default=None, metavar="RADIUS",
                        help="fit the spatio-temporal predictor instead: one filter over each subaperture's "
                             "(2R+1)x(2R+1) neighbourhood history, shared by all subapertures")
    parser.add_argument("--reconstructor", choices=("regularised", "plain"), default="regularised",
                        help="the command matrix whose modes are predicted: the loop's regularised one "
                             "(default), or the plain pseudo-inverse of D, for the paper's kind of loop "
                             "(aoc headline-points runs the pooled one as linear@plain and adaptive@plain, "
                             "the noise-aware one as linear_noise_aware@plain)")
    parser.add_argument("--noise-aware", type=float, nargs="+", default=None, metavar="MAG",
                        help="fit one modal predictor per guide-star magnitude bin between these edges "
                             "(e.g. 8 11 14 16): the noise-aware predictor")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from aocompanion.artefacts.outputs import check_output
    from aocompanion.control.linear import fit_from_samples, system_phase_metric
    from aocompanion.data.samples import TrainingSamples
    from aocompanion.sim.calibration import plain_command_matrix
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem

    out = check_output(args.out, option="--out", suffixes=(".pt",), overwrite=args.overwrite)
    if not Path(args.data).exists():
        raise FileNotFoundError(f"--data {args.data}: no campaign store there (make one with aoc dataset)")
    if args.spatiotemporal is not None and args.noise_aware is not None:
        raise ValueError("--spatiotemporal and --noise-aware exclude each other")
    if args.reconstructor == "plain" and args.spatiotemporal is not None:
        raise ValueError("--reconstructor plain: the spatio-temporal predictor predicts slopes, not the command "
                         "matrix's modes, and serves either reconstructor as fitted; drop --reconstructor")
    system = AOSystem.cached(preset(args.system))
    context = system.context
    if args.reconstructor == "plain":
        context = replace(context, command_matrix=plain_command_matrix(context.interaction_matrix))
    train, val = TrainingSamples(args.data, split="train"), TrainingSamples(args.data, split="val")
    if args.spatiotemporal is not None:
        from aocompanion.control.spatiotemporal_linear import fit_spatiotemporal

        if not 0 <= args.spatiotemporal <= 4:
            raise ValueError(f"--spatiotemporal = {args.spatiotemporal} is outside the accepted range [0, 4]")
        st = fit_spatiotemporal(train, val, system.context, radius=args.spatiotemporal)
        out.parent.mkdir(parents=True, exist_ok=True)
        st.save(out)
        print(f"spatio-temporal linear predictor (radius {st.radius}, H={st.history}, {st.weights.numel()} weights, "
              f"ridge {st.fit_report['ridge']:g}) -> {out}")
        return 0
    if args.noise_aware is not None:
        from aocompanion.control.noise_aware_linear import fit_noise_aware

        if args.structure != "modal":
            raise ValueError("--noise-aware fits per-mode ('modal') filters; drop --structure full")
        na = fit_noise_aware(train, val, context, phase=system_phase_metric(system), edges=args.noise_aware)
        for p in na.predictors:  # the command matrix it predicts the modes of, in the file
            p.fit_report["command_matrix"] = args.reconstructor
        out.parent.mkdir(parents=True, exist_ok=True)
        na.save(out)
        print(f"noise-aware linear MMSE predictor ({len(na.predictors)} magnitude bins {na.edges}, K={na.n_modes}, "
              f"H={na.history}, ridges {[p.ridge for p in na.predictors]}, {args.reconstructor} command matrix) "
              f"-> {out}")
        return 0
    predictor = fit_from_samples(train, val, context, phase=system_phase_metric(system), structure=args.structure)
    predictor.fit_report["command_matrix"] = args.reconstructor
    out.parent.mkdir(parents=True, exist_ok=True)
    predictor.save(out)
    print(f"linear MMSE predictor ({predictor.structure}, K={predictor.n_modes}, H={predictor.history}, "
          f"ridge {predictor.ridge:g}, {args.reconstructor} command matrix) -> {out}")
    return 0
