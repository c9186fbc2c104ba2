"""Compare two results directories netCDF file by netCDF file: are they the same results?

    python tools/same_results.py results/smoke /elsewhere/results/smoke

For each ``*.nc`` in the first directory: the digest of its values and coordinates
(``aocompanion.bench.experiment.results_digest``: every variable's and coordinate's dtype, shape
and raw bytes), whether the files are byte-identical, and the attributes that differ (the
provenance a run records, the code commit among them, differs between two commits by design).
Exit 0 when every file's values and coordinates are the same bits, 1 otherwise. Meant for
changes that must keep behaviour (a refactor, a faster kernel): run ``aoc reproduce --preset
smoke`` before and after, on one CPU model, and compare.
"""

from __future__ import annotations

import filecmp
import sys
from pathlib import Path

import xarray as xr

from aocompanion.bench.experiment import results_digest


def _attr_differences(a: xr.Dataset, b: xr.Dataset) -> list[str]:
    out = []
    for where, x, y in [("", a, b)] + [(f"{v}.", a[v], b[v]) for v in a.variables if v in b.variables]:
        for k in sorted(set(x.attrs) | set(y.attrs)):
            if str(x.attrs.get(k)) != str(y.attrs.get(k)):
                out.append(where + k)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    left, right = map(Path, argv)
    files = sorted(left.glob("*.nc"))
    if not files:
        print(f"no netCDF files in {left}", file=sys.stderr)
        return 2
    same_all = True
    for f in files:
        g = right / f.name
        if not g.exists():
            print(f"{f.name}: missing in {right}")
            same_all = False
            continue
        with xr.open_dataset(f, engine="h5netcdf") as a, xr.open_dataset(g, engine="h5netcdf") as b:
            a, b = a.load(), b.load()
        same = results_digest(a) == results_digest(b)
        same_all &= same
        attrs = _attr_differences(a, b)
        print(f"{f.name}: values {'same bits' if same else 'DIFFER'}; "
              f"{'byte-identical' if filecmp.cmp(f, g, shallow=False) else 'bytes differ'}"
              + (f"; attributes differ: {', '.join(attrs)}" if attrs else ""))
    return 0 if same_all else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
