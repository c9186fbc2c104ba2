"""``aoc export --checkpoint DIR --format exported|onnx``: a trained predictor as a standalone model file
(``torch.export`` program or ONNX; :mod:`aocompanion.train.export`)."""

from __future__ import annotations

import argparse

from aocompanion.train.export import FORMATS, SUFFIX


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, metavar="PATH",
                        help="training directory (best.pt, else last.pt) or checkpoint file")
    parser.add_argument("--format", choices=FORMATS, default="exported",
                        help="exported: a torch.export program (.pt2; torch.export.load(path).module()); onnx: "
                             "ONNX from it, for onnxruntime (default exported)")
    parser.add_argument("--out", default=None, help="output file (default: DIR/export/<kind>.pt2|.onnx, "
                                                     "which replaces the previous export of that checkpoint)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out file and the .json beside it")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aocompanion.artefacts.outputs import check_output
    from aocompanion.train.export import export

    if not Path(args.checkpoint).exists():
        raise FileNotFoundError(f"--checkpoint {args.checkpoint}: no training directory or checkpoint there")
    if args.out is not None:  # the default location replaces the previous export of its checkpoint by design
        out = check_output(args.out, option="--out", suffixes=(SUFFIX[args.format],),
                           overwrite=args.overwrite)
        meta = out.with_suffix(".json")
        if meta.exists() and not args.overwrite:
            raise FileExistsError(f"--out {out}: {meta} exists (the export writes its metadata there); pass "
                                  f"--overwrite to replace it, or choose another path")
    out = export(args.checkpoint, args.format, args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
