"""``aoc``: the command-line entry point. Thin: parse, call, print.

Each subcommand is a module of this package exposing ``add_arguments(parser)`` and
``run(args) -> int``, which calls the layer that owns the work; the options every command
shares are spelled once, in :mod:`aocompanion.cli.types` (``--preset``, ``--system``,
``--progress``, the help formatter); benchmarks expose a function returning a
JSON-serialisable dict. Only the module of the command being run is imported (its parser
included), so ``aoc --help`` lists the commands without importing torch or zarr.

Every failure ends in one line on stderr, ``aoc <command>: <message>``, never a traceback
(``-v`` shows it): exit 2 for bad input (a value out of range, a missing, damaged or
protected file; argparse's own errors included), 1 for a failure of the work itself, 130 on
Ctrl-C with the command that resumes. A subcommand module may set ``RESUME``: ``"again"``
(the same command resumes) or ``"--resume"`` (the same command with that flag).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import shlex
import sys

from aocompanion.artefacts.provenance import VERSION, git_head
from aocompanion.cli.types import HelpFormatter

DESCRIPTION = ("aocompanion: simulate an 8 m telescope's adaptive-optics loop, train neural predictors "
               "on pseudo-open-loop slopes, close the loop with them and regenerate the paper's figures.")
EPILOG = """examples:
  aoc simulate --magnitude 12 --steps 200        one closed loop, K-band Strehl and residual
  aoc models --verify                            check the shipped weights
  aoc reproduce --preset medium                  every figure, from the shipped weights
  aoc COMMAND --help                             the options of one command"""

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("aocompanion.cli.simulate", "run closed-loop simulations of the AO system"),
    "dataset": ("aocompanion.cli.dataset", "generate a training campaign (zarr store)"),
    "dataset-info": ("aocompanion.cli.dataset_info", "describe a campaign store"),
    "telemetry": ("aocompanion.cli.telemetry", "write campaign simulations as AOT telemetry files (FITS)"),
    "evaluate": ("aocompanion.cli.evaluate", "open-loop accuracy of the shipped predictors on AOT telemetry"),
    "fit-linear": ("aocompanion.cli.fit_linear", "fit the linear MMSE predictor on a campaign"),
    "train": ("aocompanion.cli.train", "train a predictor with the adversarial prior"),
    "export": ("aocompanion.cli.export", "export a trained predictor"),
    "models": ("aocompanion.cli.models", "list and verify the shipped trained weights (weights/)"),
    "ship": ("aocompanion.cli.models", "add trained weights to the shipped weights (weights/)"),
    "reproduce": ("aocompanion.cli.reproduce", "run the figure notebooks with papermill"),
    "headline-points": ("aocompanion.cli.headline_points",
                        "paired gains of each network at magnitude 16 and at magnitude 8 with the winds x 5"),
}

# subcommand -> examples, shown as the epilog of its --help
EXAMPLES: dict[str, tuple[str, ...]] = {
    "simulate": ("aoc simulate --magnitude 12 --steps 200",
                 "aoc simulate --magnitude 16 --batch 8 --out run.nc --progress",
                 "aoc simulate --controller oracle --json"),
    "dataset": ("aoc dataset --preset quick --out data/quick/campaign.zarr",
                "aoc dataset --preset medium --out data/medium/campaign.zarr --workers 2"),
    "dataset-info": ("aoc dataset-info --data data/quick/campaign.zarr",
                     "aoc dataset-info --data data/quick/campaign.zarr --verify --json"),
    "telemetry": ("aoc telemetry --data data/medium/campaign.zarr --out telemetry/val",
                  "aoc telemetry --data data/quick/campaign.zarr --sims 0 1 2 --out telemetry/quick"),
    "evaluate": ("aoc evaluate --telemetry telemetry/val/sim00004.fits",
                 "aoc evaluate --telemetry telemetry/val/sim00004.fits telemetry/val/sim00006.fits --models linear dense "
                 "--json"),
    "fit-linear": ("aoc fit-linear --data data/quick/campaign.zarr --out data/quick/models/linear/linear.pt",
                   "aoc fit-linear --data data/quick/campaign.zarr --out noise_aware.pt --noise-aware 8 11 14 16"),
    "train": ("aoc train --model dense --preset quick --data data/quick/campaign.zarr --out data/quick/models/dense "
              "--skip-from data/quick/models/linear/linear.pt",
              "aoc train --model lstm --preset medium --data data/medium/campaign.zarr --out runs/lstm --resume"),
    "export": ("aoc export --checkpoint data/quick/models/dense",
               "aoc export --checkpoint data/quick/models/dense --format onnx --out dense.onnx"),
    "models": ("aoc models", "aoc models --preset medium --verify", "aoc models --cards"),
    "ship": ("aoc ship quick/dense data/quick/models/dense --campaign data/quick/campaign.zarr",),
    "reproduce": ("aoc reproduce --preset quick --only 13_wind_speed", "aoc reproduce --preset auto --jobs 2",
                  "aoc reproduce --preset medium --summary-only"),
    "headline-points": ("aoc headline-points --preset medium", "aoc headline-points --preset medium --table-only"),
    "bench": ("aoc bench sim --json", "aoc bench train --quick", "aoc bench cli"),
}


def _epilog(name: str) -> str:
    return "examples:\n" + "\n".join(f"  {e}" for e in EXAMPLES[name])


# benchmark name -> "module:function"; the function takes keyword arguments parsed from
# ``--key value`` pairs and returns a dict printed as JSON.
BENCHES: dict[str, str] = {
    "sim": "aocompanion.bench.sim:bench_sim",
    "cli": "aocompanion.bench.cli:bench_cli",
    "infer": "aocompanion.bench.infer:bench_infer",
    "dataset": "aocompanion.bench.dataset:bench_dataset",
    "train": "aocompanion.bench.train:bench_train",
    "linear": "aocompanion.bench.linear:bench_linear",
    "closed-loop": "aocompanion.bench.closed_loop:bench_closed_loop",
    "experiment": "aocompanion.bench.experiment:bench_experiment",
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line, ``aoc <command>: <message>``
    (exit 2), instead of the usage block followed by the error."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _bad_input_types() -> tuple[type, ...]:
    """Exceptions that mean the user's input is wrong (exit 2); imported here, lazily,
    because their modules pull in zarr and torch."""
    types: list[type] = [ValueError, argparse.ArgumentTypeError, FileNotFoundError, FileExistsError,
                         NotADirectoryError, IsADirectoryError, PermissionError]
    for module, name in (("aocompanion.data.store", "StoreError"),
                         ("aocompanion.models.weights", "CheckpointError")):
        try:
            types.append(getattr(importlib.import_module(module), name))
        except (ImportError, AttributeError):  # pragma: no cover - a partial install
            pass
    return tuple(types)


def one_line(err: BaseException) -> str:
    """An exception's message on one line (its lines joined), or its type when it has none."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if any(line.startswith("Original Traceback") for line in lines):
        # re-raised by a torch DataLoader worker: the worker's traceback, then "module.Type: message"
        lines = [lines[-1].split(": ", 1)[-1]]
    text = "; ".join(lines)
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        text = f"{err.strerror}: {err.filename}"
    if isinstance(err, KeyError) and err.args:
        text = f"missing key {err.args[0]!r}"
    return text or type(err).__name__


def _resume_command(argv: list[str], how: str | None) -> str | None:
    if how == "again":
        return "aoc " + shlex.join(argv)
    if how == "--resume":  # --resume-if-present resumes too, and the two exclude each other
        resumes = "--resume" in argv or "--resume-if-present" in argv
        return "aoc " + shlex.join(argv if resumes else [*argv, "--resume"])
    return None


def _bench(args: argparse.Namespace) -> int:
    module, func = BENCHES[args.name].split(":")
    fn = getattr(importlib.import_module(module), func)
    if args.device is not None:
        from aocompanion.sim.device import resolve_device

        resolve_device(args.device)
    extra = {}
    if args.checkpoint is not None:
        if args.name != "infer":
            raise ValueError(f"--checkpoint is an option of aoc bench infer, not of aoc bench {args.name}")
        extra["checkpoint"] = args.checkpoint
    if args.compile:
        if args.name != "train":
            raise ValueError(f"--compile is an option of aoc bench train, not of aoc bench {args.name}")
        extra["compile"] = True
    if args.workers is not None:
        if args.name != "experiment":
            raise ValueError(f"--workers is an option of aoc bench experiment, not of aoc bench {args.name}")
        extra["workers"] = args.workers
    result = fn(quick=args.quick, device=args.device, **extra)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def _version() -> str:
    """``aoc <version>`` and the checkout's commit when run from one (``+dirty`` with local changes)."""
    head = git_head()
    return f"aoc {VERSION}" + (f" (commit {head[:12]}{'+dirty' if head.endswith('+dirty') else ''})" if head else "")


class _CommandHelp(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown one way (:class:`~aocompanion.cli.types.HelpFormatter`), examples kept
    on their lines."""


class _VersionAction(argparse.Action):
    """``--version``, its text computed only when asked (it runs git)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        parser._print_message(_version() + "\n", sys.stdout)  # stdout, as argparse's own version action
        parser.exit(0)


def command_of(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word not an option; the top-level options
    take no value), or None."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(only: str | None = "*") -> argparse.ArgumentParser:
    """The ``aoc`` parser. Every subcommand is listed; ``only`` says whose arguments are added
    (which imports that command's module): ``"*"`` all of them, a command name that one,
    None none (enough for ``aoc --help``)."""
    parser = _Parser(prog="aoc", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    parser.add_argument("-V", "--version", action=_VersionAction, help="show the version and the code's commit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_[:1].upper() + help_[1:] + ".", epilog=_epilog(name),
                           formatter_class=_CommandHelp)
        p.set_defaults(_module=module)
        if only != "*" and only != name:
            continue
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as err:  # a subcommand whose module is not built yet
            if err.name is None or not module.startswith(err.name):
                raise
            p.set_defaults(_missing=str(err))
    b = sub.add_parser("bench", help="benchmarks (JSON out)", description="Benchmarks (JSON out).",
                       epilog=_epilog("bench"), formatter_class=_CommandHelp)
    b.add_argument("name", choices=sorted(BENCHES))
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    b.add_argument("--device", default=None, help="cpu or cuda (default: all available)")
    b.add_argument("--checkpoint", default=None,
                   help="infer: a trained paper-width dense CNN; adds the closed-loop parity of the winning runtime")
    b.add_argument("--compile", action="store_true",
                   help="train: also time the step compiled with torch.compile, at one thread, for the medium and "
                        "quick networks (adds their compilation, minutes)")
    b.add_argument("--workers", type=int, default=None,
                   help="experiment: processes of one thread that share the controllers out (default: the "
                        "cores, at most 2; 1 runs the point as one figure notebook does)")
    b.set_defaults(_run=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args, extra = build_parser(command_of(argv)).parse_known_args(argv)
    except SystemExit as stop:  # argparse: --help (0) or a bad argument (2, already printed)
        return int(stop.code or 0)
    if extra:  # reported by the subcommand, whose name the top-level parser would leave out
        print(f"aoc {args.command}: unrecognized arguments: {' '.join(extra)} (see aoc {args.command} --help)",
              file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    name = f"aoc {args.command}" + (f" {args.name}" if args.command == "bench" else "")
    if getattr(args, "_missing", None):
        print(f"{name}: not available ({args._missing})", file=sys.stderr)
        return 2
    module = None
    try:
        if hasattr(args, "_run"):
            return int(args._run(args) or 0)
        module = importlib.import_module(args._module)
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        resume = _resume_command(argv, getattr(module, "RESUME", None))
        print(f"{name}: interrupted" + (f"; to resume, run: {resume}" if resume else ""), file=sys.stderr)
        return 130
    except Exception as err:
        if args.verbose:
            raise
        bad = isinstance(err, _bad_input_types())
        kind = "" if bad or isinstance(err, (OSError, RuntimeError)) else f"{type(err).__name__}: "
        print(f"{name}: {kind}{one_line(err)}", file=sys.stderr)
        return 2 if bad else 1
