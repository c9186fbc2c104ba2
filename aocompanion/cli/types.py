"""argparse value types shared by the ``aoc`` subcommands, so that one parameter has one
accepted range everywhere (``--seed -1`` was accepted by ``simulate`` and refused by
``dataset``; ``--seed`` past int64 raised an OverflowError deep inside torch)."""

from __future__ import annotations

import argparse
import math

# seeds are hashed with simulation and stream indices into int64 keys (sim/rng.py): keep the
# sum of a seed and a campaign's simulation count far below 2**63
SEED_MAX = 2**62


def seed(text: str) -> int:
    """A seed: an integer in [0, 2**62]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (accepted range [0, 2**62])") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{value} is outside the accepted range [0, 2**62]")
    return value


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer (accepted: >= {low})") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is below the accepted minimum {low}")
        return value
    parse.__name__ = f"int >= {low}"
    return parse


positive_int = _int_at_least(1)
non_negative_int = _int_at_least(0)


def finite_float(text: str) -> float:
    """A finite float (nan and inf are refused here; ranges are checked by the configs)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value:g} must be > 0")
    return value


def unit_fraction(text: str) -> float:
    """A number in [0, 1)."""
    value = finite_float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"{value:g} is outside the accepted range [0, 1)")
    return value


# --- the options every command spells the same way --------------------------------------

# workload sizes, smallest first (artefacts.paths.PRESETS; repeated here so that building a
# parser imports nothing: a test checks the two agree)
PRESETS = ("smoke", "quick", "medium", "paper")


def add_preset(parser: argparse.ArgumentParser, default: str | None, what: str, *, auto: bool = False) -> None:
    """``--preset``: a workload size (campaign, network widths, experiment sizes), one of
    :data:`PRESETS` in that order (and ``auto`` where a command resolves it)."""
    parser.add_argument("--preset", choices=PRESETS + (("auto",) if auto else ()), default=default,
                        help=f"workload size: {what}")


def add_system(parser: argparse.ArgumentParser, help: str = "system configuration") -> None:
    """``--system``: a system configuration (telescope, wavefront sensor, DM, loop)."""
    parser.add_argument("--system", default="gemini", help=help)


def add_progress(parser: argparse.ArgumentParser, default: bool = True) -> None:
    """``--progress`` / ``--no-progress``: a progress bar on stderr."""
    action = parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=default)
    action.help = "a progress bar on stderr"  # argparse's own default note would read "(default: True)"


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, written one way, ``(default: X)``, unless the
    help already says it; nothing is added for positionals, plain flags and options without a
    default. A ``--x/--no-x`` pair shows the spelling that is on by default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if isinstance(action, argparse.BooleanOptionalAction):
            on, off = action.option_strings[0], action.option_strings[-1]
            return f"{text} (default: {on if action.default else off})"
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        value = " ".join(map(str, action.default)) if isinstance(action.default, (list, tuple)) else str(action.default)
        return f"{text} (default: {value.replace('%', '%%')})"
