"""``aoc fit-linear`` keeps an existing predictor file unless ``--overwrite``."""

from __future__ import annotations

from aocompanion.cli import main
from tests.helpers import one_line


def test_fit_linear_refuses_to_overwrite(campaign, capsys):
    before = campaign["linear"].read_bytes()
    assert main(["fit-linear", "--data", str(campaign["other"]), "--out", str(campaign["linear"])]) == 2
    assert "--overwrite" in one_line(capsys.readouterr().err, "fit-linear")
    assert campaign["linear"].read_bytes() == before
