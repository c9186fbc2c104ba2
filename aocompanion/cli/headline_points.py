"""``aoc headline-points``: the paired gains of every network at the two headline operating
points (:mod:`aocompanion.paper.headline_points`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from aocompanion.cli.types import add_preset, add_progress, positive_int

# paper.headline_points.POINTS, named here so that --help imports no torch (a test keeps the two equal)
POINTS = ("mag16", "mag8_winds5")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_preset(ap, "medium", "whose trained networks and experiment sizes")
    ap.add_argument("--n-sims", type=positive_int, default=25, help="paired simulations per point")
    ap.add_argument("--points", nargs="+", default=list(POINTS), choices=list(POINTS),
                    help="mag16: magnitude 16, Table-1 winds; mag8_winds5: magnitude 8, winds x 5")
    ap.add_argument("--out", default=None, help="the netCDF file, with its .md table beside it "
                                                "(default: results/PRESET/headline_points.nc)")
    add_progress(ap)
    ap.add_argument("--table-only", action="store_true", help="rewrite the .md from an existing .nc (no simulation)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out (.nc and the .md beside it)")


def run(args: argparse.Namespace) -> int:
    import xarray as xr

    from aocompanion.artefacts import paths
    from aocompanion.artefacts.machine import cpu_model
    from aocompanion.artefacts.outputs import check_output
    from aocompanion.paper import controllers as registry, experiments as E, headline_points as H

    if args.preset not in E.EXPERIMENT_PRESETS:
        raise ValueError(f"--preset {args.preset!r} is not one of {', '.join(E.EXPERIMENT_PRESETS)}")
    out = Path(args.out) if args.out else paths.results_dir(args.preset) / "headline_points.nc"
    if args.table_only:
        if not out.is_file():
            raise FileNotFoundError(f"--table-only: {out} does not exist; run aoc headline-points --preset {args.preset}")
        ds = xr.load_dataset(out, engine="h5netcdf")
        print(H.write_table(ds, out, args.preset))
        return 0
    # every input checked before the first simulation
    if args.n_sims < 2:
        raise ValueError(f"--n-sims {args.n_sims} must be >= 2 (a confidence interval needs two simulations)")

    check_output(out, option="--out", suffixes=(".nc",), overwrite=args.overwrite)
    check_output(out.with_suffix(".md"), option="--out (its table)", suffixes=(".md",), overwrite=args.overwrite)
    nets = registry.names("network")  # and any of them trained again with other seeds
    nets += registry.seed_replicas(nets, paths.data_dir(args.preset) / "models")
    ctrls = E.preset_controllers(args.preset, nets, missing="skip")
    if not [c for c in ctrls if registry.is_network(c)]:
        raise FileNotFoundError(f"--preset {args.preset}: no trained network in {paths.data_dir(args.preset) / 'models'} "
                                f"(aoc reproduce --preset {args.preset} --only 02_training installs or trains them)")
    ctrls = H.with_plain_reconstructor(ctrls)
    ds = H.run_points(ctrls, args.preset, args.n_sims, tuple(args.points), progress=args.progress)
    ds.attrs["cpu"] = cpu_model()
    E.save(ds, out)
    print(H.write_table(ds, out, args.preset))
    return 0


