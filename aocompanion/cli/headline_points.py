"""``aoc headline-points``: the paired gains of every network at the two headline operating
points (:mod:`aocompanion.paper.headline_points`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from aocompanion.cli.types import add_preset, add_progress, positive_int

# paper.headline_points.POINTS, named here so that --help imports no torch (a test keeps the two equal)
POINTS = ("mag16", "mag8_winds5")
N_SIMS = 25


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_preset(ap, "medium", "whose trained networks and experiment sizes")
    ap.add_argument("--n-sims", type=positive_int, default=None, help=f"paired simulations per point (default {N_SIMS})")
    ap.add_argument("--points", nargs="+", default=None, choices=list(POINTS),
                    help="mag16: magnitude 16, Table-1 winds; mag8_winds5: magnitude 8, winds x 5")
    ap.add_argument("--out", default=None, help="the netCDF file, with its .md table beside it "
                                                "(default: results/PRESET/headline_points.nc)")
    add_progress(ap)
    ap.add_argument("--table-only", action="store_true", help="rewrite the .md from an existing .nc (no simulation)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out (.nc and the .md beside it)")
    ap.add_argument("--add", nargs="+", metavar="NAME", default=None,
                    help="run only these controllers (each with its @plain twin, or a twin alone: linear@plain) on the existing --out's "
                         "points and simulations and add them to it; the integrator is run again to check "
                         "that its numbers come out the same")


def run(args: argparse.Namespace) -> int:
    import xarray as xr

    from aocompanion.artefacts import paths
    from aocompanion.artefacts.machine import cpu_model
    from aocompanion.artefacts.outputs import check_output
    from aocompanion.paper import controllers as registry, experiments as E, headline_points as H

    if args.preset not in E.EXPERIMENT_PRESETS:
        raise ValueError(f"--preset {args.preset!r} is not one of {', '.join(E.EXPERIMENT_PRESETS)}")
    out = Path(args.out) if args.out else paths.results_dir(args.preset) / "headline_points.nc"
    if args.add is not None:
        return _add(args, out)
    args.n_sims = N_SIMS if args.n_sims is None else args.n_sims
    args.points = list(POINTS) if args.points is None else args.points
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
    ctrls = H.with_plain_reconstructor(ctrls, paths.data_dir(args.preset) / "models", args.preset)
    ds = H.run_points(ctrls, args.preset, args.n_sims, tuple(args.points), progress=args.progress)
    ds.attrs["cpu"] = cpu_model()
    E.save(ds, out)
    print(H.write_table(ds, out, args.preset))
    return 0


def _add(args: argparse.Namespace, out: Path) -> int:
    """--add: the named controllers run on ``out``'s simulations and added to it."""
    import xarray as xr

    from aocompanion.artefacts import paths
    from aocompanion.paper import controllers as registry, experiments as E, headline_points as H

    if args.overwrite or args.table_only:
        raise ValueError("--add adds to an existing --out; it takes neither --overwrite nor --table-only")
    if args.n_sims is not None or args.points is not None:
        raise ValueError(f"--add runs on the simulations and at the points of {out.name}; "
                         "leave --n-sims and --points out")
    if not out.is_file():
        raise FileNotFoundError(f"--add: {out} does not exist; run aoc headline-points --preset {args.preset} first")
    ds = xr.load_dataset(out, engine="h5netcdf")
    models = paths.data_dir(args.preset) / "models"
    known = registry.names("network")
    known += registry.seed_replicas(known, models)
    nets = [n.removesuffix(H.PLAIN_SUFFIX) for n in args.add if registry.is_network(n)]
    ctrls = H.with_plain_reconstructor(E.preset_controllers(args.preset, nets, missing="skip"), models, args.preset)
    unknown = [n for n in args.add if n not in ctrls or n == "integrator"]
    if unknown:
        raise ValueError(f"--add {' '.join(unknown)}: not a controller the headline points can add (the integrator "
                         f"is the check; networks trained under {models}: {', '.join(n for n in known if (models / n).is_dir())})")
    # a controller comes with its @plain twin, as in a full run
    add = [c for c in ctrls if c in args.add or c.removesuffix(H.PLAIN_SUFFIX) in args.add]
    ds = H.add_controllers(ds, {c: ctrls[c] for c in add}, ctrls["integrator"], args.preset, progress=args.progress)
    E.save(ds, out)
    print(H.write_table(ds, out, args.preset))
    return 0
