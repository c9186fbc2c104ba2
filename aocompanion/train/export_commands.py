"""``aoc export DIR --format torchscript|onnx``: a trained predictor as a standalone model file."""

from __future__ import annotations

import argparse

from aocompanion.train.export import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="training directory (best.pt, else last.pt) or checkpoint file")
    parser.add_argument("--format", choices=FORMATS, default="torchscript", help="output format")
    parser.add_argument("--out", default=None, help="output file (default: DIR/export/<kind>.ts|.onnx)")


def run(args: argparse.Namespace) -> int:
    from aocompanion.train.export import export

    out = export(args.path, args.format, args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
