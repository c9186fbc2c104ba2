"""``aoc --help`` lists the commands without importing the work behind them, and every
command's parser still builds."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from aocompanion.cli import COMMANDS, build_parser, command_of

HEAVY = ("torch", "zarr", "xarray", "dask", "numpy")


def _modules_after(argv: list[str]) -> set[str]:
    """The heavy top-level modules imported by ``aoc ARGV`` in a fresh interpreter."""
    code = ("import json, sys\nfrom aocompanion.cli import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)), file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(done.stderr.strip().splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["bogus"]])
def test_top_level_help_imports_neither_torch_nor_the_data_stack(argv):
    # the reason aoc --help took 3-7 s: building every command's parser imported torch
    assert _modules_after(argv) == set()


def test_a_command_help_imports_only_what_that_command_needs():
    # models' parser needs no torch; train's does (its presets are torch modules' configs)
    assert "torch" not in _modules_after(["models", "--help"])


def test_command_of_skips_the_top_level_options():
    assert command_of(["-v", "train", "--preset", "quick"]) == "train"
    assert command_of(["--verbose", "--help"]) is None
    assert command_of([]) is None


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_command_parses_its_help_when_built_alone(name, capsys):
    parser = build_parser(name)
    with pytest.raises(SystemExit) as stop:
        parser.parse_args([name, "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: aoc {name}")
    # the one-line help is the command's description, so its --help says what it does
    assert COMMANDS[name][1][1:] in out.replace("\n", " ")


def test_the_full_parser_and_the_lazy_one_parse_a_command_alike():
    argv = ["simulate", "--magnitude", "12", "--steps", "50"]
    full, lazy = build_parser("*").parse_args(argv), build_parser(command_of(argv)).parse_args(argv)
    assert vars(full) == vars(lazy)
