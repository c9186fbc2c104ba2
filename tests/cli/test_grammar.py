"""One CLI grammar: every command's parser is walked and held to the same rules, so a new
command or option that spells something another way fails here."""

from __future__ import annotations

import argparse
import re

import pytest

from aocompanion.artefacts import paths
from aocompanion.cli import COMMANDS, EXAMPLES, build_parser, types

# commands that do long work, and so take --progress/--no-progress
LONG = ("simulate", "dataset", "train", "reproduce", "headline-points", "telemetry", "evaluate")
# what a user-facing help must not show: issue numbers, module paths, source files
INTERNAL = re.compile(r"\bissue\b|#\d+|\baocompanion\.\w|\w+\.py\b", re.I)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser("*")
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


PARSERS = _parsers()


def _options(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in p._actions for s in a.option_strings}


def test_every_command_is_walked():
    assert set(PARSERS) == set(COMMANDS) | {"bench"}


def test_presets_and_points_are_each_one_list_in_one_order():
    assert types.PRESETS == paths.PRESETS  # named twice so that a parser imports nothing
    from aocompanion.cli import headline_points as cli_points
    from aocompanion.paper import headline_points

    assert cli_points.POINTS == tuple(headline_points.POINTS)  # likewise the headline points
    for name, p in PARSERS.items():
        opt = _options(p).get("--preset")
        if opt is None or opt.help == argparse.SUPPRESS:  # simulate's, kept only to refuse it
            continue
        assert opt.choices is not None, f"aoc {name} --preset takes any text"
        assert tuple(opt.choices) in (types.PRESETS, types.PRESETS + ("auto",)), (name, opt.choices)
        assert opt.help.startswith("workload size"), name


def test_a_system_configuration_is_system_everywhere():
    # simulate's --preset was a system configuration while the others' is a workload size
    for name, p in PARSERS.items():
        opts = _options(p)
        if "--system" in opts:
            assert opts["--system"].default == "gemini", name
    assert "--system" in _options(PARSERS["simulate"]) and "--system" in _options(PARSERS["fit-linear"])


def test_simulate_refuses_preset_naming_system(capsys):
    from aocompanion.cli import main

    assert main(["simulate", "--preset", "gemini", "--steps", "2", "--burn-in", "0"]) == 2
    err = capsys.readouterr().err
    assert "--system" in err and err.count("\n") == 1


@pytest.mark.parametrize("name", LONG)
def test_long_commands_take_both_progress_flags(name):
    opts = _options(PARSERS[name])
    assert "--progress" in opts and "--no-progress" in opts, name
    assert opts["--progress"] is opts["--no-progress"]  # one option, dest "progress"
    assert opts["--progress"].dest == "progress"


def test_no_command_has_a_lone_no_progress_flag():
    for name, p in PARSERS.items():
        opts = _options(p)
        if "--no-progress" in opts:
            assert isinstance(opts["--no-progress"], argparse.BooleanOptionalAction), name


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_help_shows_every_default_and_no_internal_reference(name, capsys):
    text = PARSERS[name].format_help()
    for a in PARSERS[name]._actions:
        if isinstance(a, argparse._HelpAction) or not a.option_strings or a.help == argparse.SUPPRESS:
            continue
        assert a.help, f"aoc {name} {a.option_strings[0]} has no help"
        if a.default not in (None, False, argparse.SUPPRESS):
            formatter = PARSERS[name]._get_formatter()
            assert "default" in formatter._get_help_string(a), f"aoc {name} {a.option_strings[0]}: default not shown"
    assert not INTERNAL.search(text), (name, INTERNAL.search(text).group(0))


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_command_has_examples_that_parse(name):
    text = PARSERS[name].format_help()
    assert "examples:" in text and EXAMPLES[name]
    parser = build_parser(name)
    for example in EXAMPLES[name]:
        argv = example.split()
        assert argv[:2] == ["aoc", name], example
        parser.parse_args(argv[1:])  # an example that does not parse raises SystemExit


def test_inputs_are_options_spelled_one_way():
    # a campaign store is --data, a trained network --checkpoint; no command takes them positionally
    for name in ("dataset-info", "fit-linear", "train"):
        assert "--data" in _options(PARSERS[name]), name
    assert "--checkpoint" in _options(PARSERS["export"])
    positionals = {name: [a.dest for a in p._actions if not a.option_strings and not isinstance(a, argparse._HelpAction)]
                   for name, p in PARSERS.items()}
    assert {k: v for k, v in positionals.items() if v} == {"ship": ["name", "source"], "bench": ["name"]}


def test_a_damaged_file_exits_2_in_both_verifiers():
    # the README's table: 2 is bad input, a damaged file included
    for name in ("models", "dataset-info"):
        assert "exit 2" in _options(PARSERS[name])["--verify"].help, name
