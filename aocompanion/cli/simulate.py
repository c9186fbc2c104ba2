"""``aoc simulate``: closed-loop runs of the configured AO system."""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch

from aocompanion.cli.types import add_progress, add_system, finite_float, non_negative_int, positive_int, seed
from aocompanion.sim.config import preset

OUT_SUFFIXES = (".nc", ".zarr", ".fits")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_system(p, help="system configuration (gemini: the paper's Gemini-like 8 m system)")
    # --preset is a workload size in the other commands: refused here with the name to use
    p.add_argument("--preset", dest="_preset", default=None, help=argparse.SUPPRESS)
    p.add_argument("--magnitude", type=finite_float, default=8.0, help="NGS R magnitude (default 8)")
    p.add_argument("--r0", type=finite_float, default=None, help="r0 at 500 nm, m (default 0.15)")
    p.add_argument("--L0", type=finite_float, default=None, help="outer scale, m (default 30)")
    p.add_argument("--wind-speed", type=finite_float, nargs="+", default=None, metavar="V",
                   help="wind speed per layer, m/s (default 5 10 25)")
    p.add_argument("--wind-dir", type=finite_float, nargs="+", default=None, metavar="D",
                   help="wind direction per layer, deg (default 0 90 200)")
    p.add_argument("--steps", type=positive_int, default=500, help="frames to run (default 500)")
    p.add_argument("--burn-in", type=non_negative_int, default=100, help="frames excluded from Strehl (default 100)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the first simulation (default 0)")
    p.add_argument("--batch", type=positive_int, default=1, help="simulations, seeds seed..seed+B-1 (default 1)")
    p.add_argument("--controller", choices=("integrator", "oracle", "lagged-oracle", "dm-best-fit", "open"),
                   default="integrator",
                   help="integrator (POL, default); oracle: M s*(t), no lag, no noise; lagged-oracle: the oracle's "
                        "command after the loop's delay; dm-best-fit: the DM's least-squares fit F+ Phi(t) (the "
                        "fitting error); open: no correction")
    p.add_argument("--no-noise", action="store_true", help="no photon or read noise in the wavefront sensor")
    p.add_argument("--gain", type=finite_float, default=None, help="integrator gain (default 0.35)")
    p.add_argument("--wfs-mode", choices=("diffractive", "geometric"), default=None,
                   help="wavefront-sensor model: diffractive (the spots imaged, default) or geometric (mean gradients)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--out", default=None, help="write the run: netCDF (h5netcdf) for .nc, zarr for .zarr, AOT telemetry for .fits (the "
                        "slopes of every frame, one file a simulation: NAME-I.fits with --batch > 1)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_progress(p, default=False)


def run(args: argparse.Namespace) -> int:
    from aocompanion.artefacts.outputs import check_output
    from aocompanion.control.integrator import POLIntegrator
    from aocompanion.control.reference import DMBestFit, LaggedOracle, OpenLoop, Oracle
    from aocompanion.sim.device import resolve_device
    from aocompanion.sim.loop import AOSystem
    from aocompanion.sim.params import SimParams

    overrides = {}
    if args.wfs_mode:
        overrides["wfs.mode"] = args.wfs_mode
    if args.gain is not None:
        overrides["loop.gain"] = args.gain
    try:
        if args._preset is not None:
            raise ValueError(f"--preset {args._preset}: the system configuration is --system here (--preset is a "
                             f"workload size in dataset, train and reproduce)")
        cfg = preset(args.system, overrides)
        if args.batch < 1:
            raise ValueError(f"--batch = {args.batch} must be >= 1")
        if args.steps < 1:
            raise ValueError(f"--steps = {args.steps} must be >= 1")
        if not 0 <= args.burn_in < args.steps:
            raise ValueError(f"--burn-in = {args.burn_in} must be in [0, steps) = [0, {args.steps})")
        L = cfg.atmosphere.n_layers
        kw = {"magnitude": args.magnitude}
        if args.r0 is not None:
            kw["r0_m"] = args.r0
        if args.L0 is not None:
            kw["L0_m"] = args.L0
        for name, val in (("wind_speed_mps", args.wind_speed), ("wind_dir_deg", args.wind_dir)):
            if val is not None:
                if len(val) != L:
                    raise ValueError(f"--{name.split('_')[0]}-{name.split('_')[1]} takes {L} values (one per layer), got {len(val)}")
                kw[name] = torch.tensor(val, dtype=torch.float64).expand(args.batch, L)
        params = SimParams.from_config(cfg, batch=args.batch, seed=args.seed, **kw)
        device = resolve_device(args.device)
        out = None if args.out is None else check_output(args.out, option="--out", suffixes=OUT_SUFFIXES,
                                                         overwrite=args.overwrite)
        if out is not None and out.suffix.lower() == ".fits" and args.batch > 1:
            out_files = [check_output(out.with_name(f"{out.stem}-{i}.fits"), option="--out", suffixes=(".fits",),
                                      overwrite=args.overwrite) for i in range(args.batch)]
        else:
            out_files = [out]
    except ValueError as err:
        print(f"aoc simulate: {err}", file=sys.stderr)
        return 2
    controller = {"integrator": lambda: POLIntegrator(cfg.loop.gain), "oracle": Oracle, "lagged-oracle": LaggedOracle,
                  "dm-best-fit": DMBestFit, "open": OpenLoop}[args.controller]()
    t0 = time.perf_counter()
    system = AOSystem.cached(cfg, device)
    system.check_wind(params.wind_speed_mps)  # before the calibration and the run
    ds = system.run(params, controller, steps=args.steps, burn_in=args.burn_in,
                    record_frames=None if args.out else [], progress=args.progress, noise=not args.no_noise)
    seconds = time.perf_counter() - t0
    bad = [v for v in ("strehl_k", "strehl_marechal", "rms_nm") if not bool(torch.isfinite(torch.as_tensor(ds[v].values)).all())]
    if bad:  # a NaN is never a result (and not valid JSON)
        raise RuntimeError(f"the simulation produced non-finite {', '.join(bad)} (seeds {params.seed.tolist()}); "
                           f"nothing was written")
    if out is not None:
        if out.suffix.lower() == ".fits":
            from aocompanion.data.telemetry import run_recordings, write_aot

            for f, rec in zip(out_files, run_recordings(ds)):
                write_aot(f, system, rec, overwrite=args.overwrite)
        elif out.suffix.lower() == ".zarr":
            import warnings

            with warnings.catch_warnings():  # zarr v3's notes on string dtypes and consolidation
                warnings.simplefilter("ignore")
                ds.to_zarr(out, mode="w")
        else:
            ds.to_netcdf(out, engine="h5netcdf")
    one = args.batch == 1
    pick = (lambda v: float(v[0])) if one else (lambda v: [float(x) for x in v])
    result = {
        "controller": controller.name,
        "strehl_k": pick(ds.strehl_k.values),
        "strehl_marechal": pick(ds.strehl_marechal.values),
        "rms_nm": pick(ds.rms_nm.values[:, args.burn_in:].mean(1)),
        "photons_per_subap": pick(ds.photons_per_subap.values),
        "noise": not args.no_noise,
        "magnitude": args.magnitude,
        "steps": args.steps,
        "burn_in": args.burn_in,
        "seeds": [int(s) for s in ds.seed.values],
        "seconds": seconds,
        "loop_seconds": float(ds.attrs["seconds"]),
        "device": str(system.device),
    }
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        for k, v in result.items():
            print(f"{k:18s} {v}")
        if out is not None:
            print(f"wrote {', '.join(map(str, out_files))}")
    return 0
