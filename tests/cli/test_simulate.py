"""``aoc simulate``: out-of-range values and a bad output path are refused before any simulation,
the output's format follows its extension, and a non-finite result is an error, never a NaN in
the JSON."""

from __future__ import annotations

import json
import math

import pytest
import torch

from aocompanion.cli import main
from tests.helpers import one_line


@pytest.mark.parametrize("argv, word", [
    (["--wind-speed", "1e9", "10", "25"], "wind_speed_mps"),
    (["--wind-speed", "900", "10", "25"], "pixels per frame"),
    (["--L0", "1e12"], "L0_m"),
    (["--r0", "1e-9"], "r0_m"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "100000000000000000000"], "--seed"),
    (["--device", "cuda:7"], "--device"),
    (["--out", "run.txt"], "extension"),
])
def test_simulate_refuses_before_running(argv, word, tmp_path, monkeypatch, capsys):
    """Before: --wind-speed 1e9 hung, --L0 1e12 printed "strehl_k": NaN with exit 0, --r0 1e-9
    and --seed -1 ran, run.txt was written as netCDF."""
    from aocompanion.sim import loop

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(loop.AOSystem, "run", lambda *a, **k: pytest.fail("simulated before checking its input"))
    if argv[0] == "--device" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", *argv]) == 2
    assert word in one_line(capsys.readouterr().err, "simulate")
    assert list(tmp_path.iterdir()) == []


def test_simulate_checks_its_output_directory_first(tmp_path, monkeypatch, capsys):
    from aocompanion.sim import loop

    monkeypatch.setattr(loop.AOSystem, "run", lambda *a, **k: pytest.fail("simulated before checking --out"))
    (tmp_path / "file").write_text("x")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", "--out", str(tmp_path / "file" / "run.nc")]) == 2
    assert "not a directory" in one_line(capsys.readouterr().err, "simulate")
    (tmp_path / "run.nc").write_text("keep")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", "--out", str(tmp_path / "run.nc")]) == 2
    assert "--overwrite" in one_line(capsys.readouterr().err, "simulate")
    assert (tmp_path / "run.nc").read_text() == "keep"


def test_simulate_writes_zarr_for_zarr(tmp_path, capsys):
    import xarray as xr

    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--out", str(tmp_path / "run.zarr")]) == 0
    assert xr.open_zarr(tmp_path / "run.zarr").sizes["frame"] == 4


def test_a_non_finite_result_is_an_error_not_json_nan(tmp_path, monkeypatch, capsys):
    from aocompanion.sim import loop

    real = loop.AOSystem.run

    def nan_run(self, *a, **k):
        ds = real(self, *a, **k)
        ds["strehl_k"][:] = math.nan
        return ds

    monkeypatch.setattr(loop.AOSystem, "run", nan_run)
    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--json", "--out", str(tmp_path / "r.nc")]) == 1
    captured = capsys.readouterr()
    assert "non-finite strehl_k" in one_line(captured.err, "simulate")
    assert captured.out == "" and not (tmp_path / "r.nc").exists()


def test_json_output_of_simulate_is_strict_json(capsys):
    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--json"]) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
