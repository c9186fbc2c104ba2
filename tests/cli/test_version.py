"""``aoc --version``."""

from __future__ import annotations

from aocompanion.artefacts.provenance import VERSION
from aocompanion.cli import main


def test_version_names_the_package_version_and_exits_0(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"aoc {VERSION}") and "\n" not in out
