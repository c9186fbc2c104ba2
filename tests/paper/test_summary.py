"""results/summary.md: paired relative gains per magnitude, and no ratio where the integrator lost lock."""

from __future__ import annotations

import numpy as np
import xarray as xr

from aocompanion.cli import main
from aocompanion.paper.reproduce import write_summary
from tests.helpers import one_line


def test_summary_gains_are_paired_and_lost_lock_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    mags = np.array([8.0, 16.0])
    s = np.zeros((3, 2, 4))  # controller, magnitude, sim
    s[0, 0] = [0.80, 0.82, 0.84, 0.86]          # integrator, mag 8
    s[1, 0] = s[0, 0] * np.array([1.1, 1.1, 1.2, 1.2])  # dense: +15 % ± 5.8 % (paired)
    s[0, 1] = 0.02                               # integrator lost lock at mag 16
    s[1, 1] = 0.3
    s[2] = 0.9                                   # oracle
    ds = xr.Dataset({"strehl_k": (("controller", "magnitude", "sim"), s)},
                    coords={"controller": ["integrator", "dense", "oracle"], "magnitude": mags,
                            "photons_per_subap": ("magnitude", [2143.2, 1.35])})
    out = tmp_path / "results"
    out.mkdir()
    ds.to_netcdf(out / "11_strehl_vs_magnitude.nc", engine="h5netcdf")
    text = write_summary("quick", timings={}).read_text()
    gain = 100 * (s[1, 0] / s[0, 0] - 1)
    assert f"| 8 | 2143.20 | {gain.mean():+.1f} ± {gain.std():.1f} |" in text
    assert "| 16 | 1.35 | integrator lost lock (2.0 %) |" in text


def test_summary_compares_each_network_with_the_best_linear_predictor(tmp_path, monkeypatch):
    """Issue 13 part 3: per magnitude, the linear predictor of highest mean Strehl is named and
    each network's paired gain over it carries a 95 % Student-t interval."""
    from scipy import stats

    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    s = np.zeros((4, 1, 3))  # controller, magnitude, sim
    s[0, 0] = [0.80, 0.81, 0.82]                 # integrator
    s[1, 0] = [0.84, 0.85, 0.86]                 # linear
    s[2, 0] = [0.83, 0.86, 0.90]                 # adaptive: best mean (0.863)
    s[3, 0] = s[2, 0] * np.array([1.02, 1.05, 1.08])  # dense
    ds = xr.Dataset({"strehl_k": (("controller", "magnitude", "sim"), s)},
                    coords={"controller": ["integrator", "linear", "adaptive", "dense"], "magnitude": [16.0],
                            "photons_per_subap": ("magnitude", [1.35])})
    out = tmp_path / "results"
    out.mkdir()
    ds.to_netcdf(out / "11_strehl_vs_magnitude.nc", engine="h5netcdf")
    text = write_summary("quick", timings={}).read_text()
    g = np.array([2.0, 5.0, 8.0])
    half = stats.t.ppf(0.975, 2) * g.std(ddof=1) / np.sqrt(3)
    assert f"| 16 | adaptive (86.3) | {g.mean():+.1f} ± {half:.1f} |" in text, text


def test_summary_only_without_results_is_an_error(tmp_path, monkeypatch, capsys):
    """Before: a header-only summary and exit 0."""
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    assert main(["reproduce", "--preset", "smoke", "--summary-only"]) == 2
    assert "no results" in one_line(capsys.readouterr().err, "reproduce")
    assert not (tmp_path / "results" / "smoke" / "summary.md").exists()


def test_a_paper_summary_does_not_replace_the_quick_one(tmp_path, monkeypatch, capsys):
    """Before: paper's results lay at the top level with quick's, so ``--preset paper
    --summary-only`` found the quick results and wrote over results/summary.md under the header
    'preset paper'. Now paper has its own results/paper, where there are none: exit 2."""
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    top = tmp_path / "results"
    top.mkdir()
    (top / "11_strehl_vs_magnitude.nc").write_bytes(b"the quick preset's")
    (top / "summary.md").write_text("quick summary\n")
    assert main(["reproduce", "--preset", "paper", "--summary-only"]) == 2
    assert "no results" in one_line(capsys.readouterr().err, "reproduce")
    assert (top / "summary.md").read_text() == "quick summary\n"
    from aocompanion.artefacts import paths

    assert paths.results_dir("paper", create=False) == top / "paper"
    assert paths.figures_dir("paper") == tmp_path / "figures" / "paper"
