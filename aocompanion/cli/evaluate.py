"""``aoc evaluate --telemetry FILE ...``: the open-loop accuracy of the predictors on AOT
telemetry, as ``02_training`` reports it on a campaign: per guide-star magnitude bin, the RMS
wavefront error each predictor's error two frames ahead would leave on the mirror (nm).

Predictors: ``persistence`` (the newest frame), the preset's shipped linear predictors (pooled,
noise-aware: each file through its guide star's magnitude bin, spatio-temporal; named as in the
figures, ``linear``, ``linear_noise_aware``, ``linear_spatiotemporal``) and its shipped open-loop
networks (or those ``--models`` names). Files written by ``aoc telemetry``
carry the best-fit slopes and are scored against them; a file without them is scored against
its own POL slopes two frames ahead, which include the measurement noise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from aocompanion.cli.types import add_preset, add_progress, non_negative_int, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--telemetry", required=True, nargs="+", metavar="FILE",
                        help="AOT files (.fits), e.g. written by aoc telemetry")
    add_preset(parser, "medium", "whose shipped predictors are evaluated")
    parser.add_argument("--models", nargs="+", default=None, metavar="MODEL",
                        help="these shipped predictors of the preset (default: the linear predictors and every "
                             "open-loop network)")
    parser.add_argument("--checkpoint", nargs="+", default=(), metavar="PATH",
                        help="also these trained networks (training directories or checkpoints), named by their "
                             "directory")
    parser.add_argument("--n-samples", type=positive_int, default=None, metavar="N",
                        help="a random subset of N samples, the same for every predictor (default: all)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the subset (default 0)")
    parser.add_argument("--out", default=None, help="write the result as netCDF (.nc)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_progress(parser)


def _linear_name(model: str, e: dict) -> str:
    """The controller registry's name of a shipped linear predictor (``noise_aware`` ->
    ``linear_noise_aware``): the first linear entry whose artefact the file installs as."""
    from aocompanion.paper import controllers as registry

    return next((n for n in registry.names("linear") if registry.entry(n).artefact == e.get("install_as")), model)


def _predictors(preset: str, models: list[str] | None, checkpoints=()) -> tuple[dict, float | None]:
    """(name -> predictor, the networks' common normalisation in arcsec, None without networks):
    persistence, the shipped ``models`` of ``preset`` and the networks of ``checkpoints``."""
    # imported when the command runs, not when aoc builds its parsers (start-up time)
    from aocompanion.control.linear import REGULARISED
    from aocompanion.models.weights import predictor_from_checkpoint
    from aocompanion.zoo import shipped

    entries = {e["name"].split("/", 1)[1]: e for e in shipped.list_models(preset)}
    if models is None:
        # the loop's linear predictors, not their fits for the plain pseudo-inverse (the headline
        # points' @plain twins): the open-loop error is read on the loop's command matrix
        models = [m for m, e in entries.items()
                  if (e["type"] == "network" and "fine_tune" not in e)
                  or (e["type"] == "linear" and e.get("command_matrix", REGULARISED) == REGULARISED)]
        models.sort(key=lambda m: (entries[m]["type"] != "linear", m != "linear"))  # the linear ones first
    unknown = [m for m in models if m not in entries]
    if unknown:
        raise ValueError(f"--models {' '.join(unknown)}: not shipped for preset {preset} "
                         f"(shipped: {', '.join(entries) or 'none'})")
    predictors: dict = {"persistence": "persistence"}
    scales = {}
    for m in models:
        e = entries[m]
        if e["type"] == "network":
            net, ck = predictor_from_checkpoint(shipped.verify(f"{preset}/{m}"))
            predictors[m] = net
            scales[m] = float(ck["scale_arcsec"])
        elif e["type"] == "linear":  # under the name the figures and 02_training give it
            predictors[_linear_name(m, e)] = shipped.load_predictor(f"{preset}/{m}")
        else:
            raise ValueError(f"--models {m}: a {e['type']}, not a predictor")
    for path in checkpoints:
        p = Path(path)
        name = p.name if p.is_dir() else p.parent.name
        if name in predictors:
            raise ValueError(f"--checkpoint {path}: the name {name!r} is taken (by a shipped predictor or another "
                             f"checkpoint)")
        net, ck = predictor_from_checkpoint(p)
        predictors[name] = net
        scales[name] = float(ck["scale_arcsec"])
    if not scales:
        return predictors, None
    # one normalisation feeds every network: campaigns regenerated on another CPU model differ
    # in their last bits (0.1953261 against 0.1953247 arcsec for medium, 7e-6 apart), which moves
    # no score; a real difference would
    lo, hi = min(scales.values()), max(scales.values())
    if hi / lo - 1 > 1e-4:
        raise ValueError(f"the networks were trained with different normalisations ({scales}); evaluate them apart")
    return predictors, next(iter(scales.values()))


def run(args: argparse.Namespace) -> int:
    import json

    from aocompanion.artefacts.outputs import check_output
    from aocompanion.artefacts.provenance import cf_attributes
    from aocompanion.data.telemetry import read_aot
    from aocompanion.sim.config import SystemConfig, preset
    from aocompanion.sim.loop import AOSystem
    from aocompanion.train.open_loop import telemetry_open_loop_error

    out = None if args.out is None else check_output(args.out, option="--out", suffixes=(".nc",),
                                                     overwrite=args.overwrite)
    predictors, scale = _predictors(args.preset, args.models, args.checkpoint)  # before reading: the cheaper check
    recordings = [read_aot(f) for f in args.telemetry]
    configs = {r.extra.get("config_json") or "" for r in recordings}
    if len(configs) > 1:
        raise ValueError("--telemetry: the files describe different systems; evaluate them apart")
    config = configs.pop()
    system = AOSystem.cached(SystemConfig.from_json(config) if config else preset("gemini"))
    if scale is None:  # no network: the normalisation cancels out of the linear and persistence predictions
        scale = 1.0
    ds = telemetry_open_loop_error(recordings, system, predictors, scale_arcsec=scale, n_samples=args.n_samples,
                                   seed=args.seed, progress=args.progress)
    ds.attrs["predictors_preset"] = args.preset
    if out is not None:
        ds.attrs = cf_attributes(ds.attrs, "aocompanion: open-loop accuracy on AOT telemetry",
                                 f"aoc evaluate on {len(recordings)} files")
        ds.to_netcdf(out, engine="h5netcdf")
    table = ds.wfe_rms_nm.to_pandas()
    if args.json:
        print(json.dumps({"wfe_rms_nm": {p: dict(zip(ds.magnitude_bin.values.tolist(), map(float, row)))
                                         for p, row in zip(ds.predictor.values.tolist(), ds.wfe_rms_nm.values)},
                          "n_samples": dict(zip(ds.magnitude_bin.values.tolist(), map(int, ds.n_samples.values))),
                          "target": ds.attrs["target"], "n_recordings": len(recordings)}))
    else:
        print(f"mirror error of the prediction two frames ahead, nm RMS, against the {ds.attrs['target'].replace('_', ' ')} "
              f"({int(ds.n_samples.sum())} samples of {len(recordings)} files; columns: guide-star R magnitude)")
        print(table.round(1).to_string())
        if out is not None:
            print(f"wrote {out}")
    return 0

