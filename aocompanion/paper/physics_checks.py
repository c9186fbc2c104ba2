"""Physical invariants every figure's results must satisfy, asserted by the notebooks' final cells.

They compare controllers on the *same* runs (the experiments pair every controller on one set
of seeds: same atmosphere, same photon-noise seeds), so no statistical allowance is needed
where the invariant is exact, and the allowance is stated where it is not:

- :func:`oracle_on_top`: the oracle (noise-free best-fit slopes s* of the current frame through
  the command matrix, no delay) at or above every causal controller, per run. Not a theorem —
  M s* is not the DM's least-squares fit F⁺Φ — but a controller beating it would have to
  predict the future better than the present is known without noise; measured margins on the
  quick results are at least 0.02 of Strehl, so the tolerance is 0.
- :func:`best_fit_on_top`: the DM's least-squares fit F⁺Φ at or above the oracle, per run: exact
  (least squares minimises the residual phase variance each frame; Strehl is monotone in it
  through the Maréchal approximation only, so the K Strehl from the PSF gets 1e-4 of slack).
- :func:`non_increasing_with_magnitude`: the integrator's Strehl does not rise as the guide star
  gets fainter, per simulation (same seeds at every magnitude). The noise variance grows with
  magnitude, but at the bright end (magnitudes 6-8, > 2 000 photons per subaperture) it is
  below 1 nm² and other photon realisations move the Strehl by ~1e-4 either way; tolerance 1e-3.

Each raises ``AssertionError`` naming the offending runs.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

STREHL = "strehl_k"


def _violations(diff: xr.DataArray, limit: int = 5) -> str:
    flat = diff.to_dataframe(name="excess").reset_index()
    flat = flat[flat["excess"] > 0].sort_values("excess", ascending=False)
    return flat.head(limit).to_string(index=False)


# non-causal references, above the oracle or beside it by construction, not controllers to rank
REFERENCES = ("dm-best-fit",)


def oracle_on_top(ds: xr.Dataset, oracle: str = "oracle", var: str = STREHL, tol: float = 0.0) -> float:
    """Assert ``var`` of ``oracle`` >= that of every other controller on each run (+``tol``),
    and the DM best fit (where present) at or above the oracle (1e-4 of slack: exact in
    residual variance, see :func:`best_fit_on_top`); returns the smallest margin (oracle minus
    the best other controller)."""
    names = [str(c) for c in ds.controller.values]
    if oracle not in names:
        raise ValueError(f"oracle = {oracle!r} is not among the controllers {names}")
    s = ds[var]
    if "dm-best-fit" in names:
        below = s.sel(controller=oracle) - s.sel(controller="dm-best-fit") - 1e-4
        if float(below.max()) > 0:
            raise AssertionError("the oracle beats the DM best fit F+Phi on the same run:\n" + _violations(below))
    others = s.drop_sel(controller=[oracle, *[r for r in REFERENCES if r in names]])
    excess = others - s.sel(controller=oracle) - tol
    if float(excess.max()) > 0:
        raise AssertionError(f"a controller beats the {oracle} on the same run by more than {tol}:\n"
                             + _violations(excess))
    return float(-(others - s.sel(controller=oracle)).max())


def best_fit_on_top(residual_var_nm2: xr.DataArray, best_fit: str = "dm-best-fit", oracle: str = "oracle",
                    dim: str = "run", rtol: float = 1e-6) -> None:
    """Assert the DM least-squares fit leaves no more residual variance than the oracle, per run
    (``residual_var_nm2`` with a ``dim`` coordinate naming the runs)."""
    bf, o = residual_var_nm2.sel({dim: best_fit}), residual_var_nm2.sel({dim: oracle})
    excess = bf - o * (1 + rtol)
    if float(excess.max()) > 0:
        raise AssertionError(f"the {best_fit} leaves more residual variance than the {oracle}:\n" + _violations(excess))


def non_increasing_with_magnitude(ds: xr.Dataset, controller: str = "integrator", var: str = STREHL,
                                  tol: float = 1e-3) -> float:
    """Assert ``var`` of ``controller`` does not rise by more than ``tol`` from one magnitude to
    the next fainter one, per simulation; returns the largest rise found."""
    s = ds[var].sel(controller=controller).sortby("magnitude")
    if s.sizes.get("magnitude", 0) < 2:
        return float("-inf")
    rise = s.diff("magnitude")
    if float(rise.max()) > tol:
        raise AssertionError(f"the {controller}'s {var} rises with magnitude by more than {tol} on the same seeds:\n"
                             + _violations(rise - tol))
    return float(rise.max())


def finite_strehl(ds: xr.Dataset, var: str = STREHL) -> None:
    """Assert every Strehl is finite and in [0, 1] (1e-4 of slack for the PSF sampling)."""
    s = np.asarray(ds[var].values)
    if not (np.isfinite(s).all() and (s >= 0).all() and (s <= 1.0001).all()):
        raise AssertionError(f"{var} has values outside [0, 1] or non-finite: min {np.nanmin(s)}, max {np.nanmax(s)}")
