"""``aoc telemetry``: write a campaign's simulations as AOT telemetry files (Adaptive Optics
Telemetry, FITS), one file a simulation, with the system described (telescope, Shack–Hartmann
geometry, DM, loop rate, delay), the POL slopes and the best-fit slopes they are scored against.
``aoc evaluate --telemetry`` reads them, and so does aotpy."""

from __future__ import annotations

import argparse

from aocompanion.cli.types import add_progress, non_negative_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="STORE", help="campaign store (aoc dataset)")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the files, simNNNNN.fits")
    parser.add_argument("--split", choices=("train", "val", "test"), default="val",
                        help="the simulations of this split, as training splits the campaign")
    parser.add_argument("--sims", type=non_negative_int, nargs="+", default=None, metavar="I",
                        help="these simulations instead of a split")
    parser.add_argument("--overwrite", action="store_true", help="replace files that exist")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    from aocompanion.artefacts.outputs import check_output_dir
    from aocompanion.data.telemetry import export_campaign

    out = check_output_dir(args.out, option="--out")
    written = export_campaign(args.data, out, split=args.split, sims=args.sims, overwrite=args.overwrite,
                              progress=args.progress)
    what = f"simulations {args.sims}" if args.sims else f"the {args.split} split's simulations"
    print(f"wrote {len(written)} AOT files ({what}) to {out}")
    return 0
