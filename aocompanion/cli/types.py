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
