"""``aoc``: the command-line entry point. Thin: parse, call, print.

Each subcommand lives in the module that owns its work and exposes
``add_arguments(parser)`` and ``run(args) -> int``; benchmarks expose a function returning a
JSON-serialisable dict. Modules are imported lazily so ``aoc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("aocompanion.sim.commands", "run closed-loop simulations of the AO system"),
    "dataset": ("aocompanion.data.commands", "generate a training campaign (zarr store)"),
    "dataset-info": ("aocompanion.data.commands_info", "describe a campaign store"),
    "fit-linear": ("aocompanion.train.linear_commands", "fit the linear MMSE predictor on a campaign"),
    "train": ("aocompanion.train.commands", "train a predictor with the adversarial prior"),
    "export": ("aocompanion.train.export_commands", "export a trained predictor"),
    "reproduce": ("aocompanion.reproduce", "run the figure notebooks with papermill"),
}

# benchmark name -> "module:function"; the function takes keyword arguments parsed from
# ``--key value`` pairs and returns a dict printed as JSON.
BENCHES: dict[str, str] = {
    "sim": "aocompanion.sim.bench:bench_sim",
    "infer": "aocompanion.models.bench:bench_infer",
    "dataset": "aocompanion.data.bench:bench_dataset",
    "train": "aocompanion.train.bench:bench_train",
}


def _bench(args: argparse.Namespace) -> int:
    module, func = BENCHES[args.name].split(":")
    fn = getattr(importlib.import_module(module), func)
    result = fn(quick=args.quick, device=args.device)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aoc", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as err:  # a subcommand whose module is not built yet
            if err.name is None or not module.startswith(err.name):
                raise
            p.set_defaults(_missing=str(err))
    b = sub.add_parser("bench", help="benchmarks (JSON out)")
    b.add_argument("name", choices=sorted(BENCHES))
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    b.add_argument("--device", default=None, help="cpu or cuda (default: all available)")
    b.set_defaults(_run=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if hasattr(args, "_run"):
        return args._run(args)
    if getattr(args, "_missing", None):
        print(f"aoc {args.command}: not available ({args._missing})", file=sys.stderr)
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
