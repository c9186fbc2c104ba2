"""``aoc export DIR --format torchscript|onnx``: a trained predictor as a standalone model file."""

from __future__ import annotations

import argparse

from aocompanion.train.export import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="training directory (best.pt, else last.pt) or checkpoint file")
    parser.add_argument("--format", choices=FORMATS, default="torchscript", help="output format")
    parser.add_argument("--out", default=None, help="output file (default: DIR/export/<kind>.ts|.onnx)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aocompanion.outputs import check_output
    from aocompanion.train.export import export

    if not Path(args.path).exists():
        raise FileNotFoundError(f"{args.path}: no training directory or checkpoint there")
    if args.out is not None:  # an export replaces the previous export of its checkpoint by design
        check_output(args.out, option="--out", suffixes=(".ts" if args.format == "torchscript" else ".onnx",),
                     overwrite=True)
    out = export(args.path, args.format, args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
