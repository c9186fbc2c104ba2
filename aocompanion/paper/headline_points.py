"""The two headline operating points: magnitude 16 (Table-1 winds) and magnitude 8 with the
winds × 5; each network's paired K-Strehl gain over the POL integrator, the optimised-gain
integrator, the paper's classical loop (integrator_paper) and the linear predictors, mean and
95 % CI over simulations; each network and each linear predictor (refitted for it where it
predicts the command matrix's modes) also through the plain pseudo-inverse (``@plain``).

The points are those of the figures, on the same simulations: magnitude 16 is
``11_strehl_vs_magnitude``'s (``experiments.strehl_vs_magnitude`` restricted to one magnitude:
the same atmospheres at every magnitude), magnitude 8 × 5 is ``13_wind_speed``'s
(``experiments.wind_speed``: one seed for every point), there with ``n_sims`` simulations (the
paper gives no size for its wind figure; 25 as at a magnitude point). Run on their own, they
cost what two magnitude points cost, not the whole figures: on a 2-core machine the medium
figures take hours (see the README), these two points minutes.

``aoc headline-points --preset medium`` writes
``results/<preset>/headline_points.nc`` and ``headline_points.md``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from aocompanion.control.plain_reconstructor import PlainReconstructor
from aocompanion.paper import controllers as registry, experiments as E
from aocompanion.paper.statistics import LOCK_STREHL, Stat, best_linear, gain_over

log = logging.getLogger(__name__)

WHAT = __doc__.split("\n\n")[0]  # what the table says it is (its first paragraph)

POINTS = {"mag16": {"magnitude": 16.0, "wind_multiplier": 1.0},
          "mag8_winds5": {"magnitude": 8.0, "wind_multiplier": 5.0}}


PLAIN_SUFFIX = registry.PLAIN_SUFFIX


def with_plain_reconstructor(controllers: dict, models_dir: Path | None = None, preset: str | None = None) -> dict:
    """``controllers`` plus, for each network, the same network through the plain pseudo-inverse
    of D (``<name>@plain``), to be read against ``integrator_paper``: the paper's kind of gain,
    over an unregularised reconstructor.

    A linear predictor of ``controllers`` joins the same way when ``models_dir`` holds the
    artefact its registry entry names for D+ (``plain_artefact``): a modal predictor predicts
    only the modes of the command matrix it was fitted for, so it needs a fit in D+'s row space
    (``aoc fit-linear --reconstructor plain``); the spatio-temporal one predicts slopes and
    serves D+ as fitted. Without the artefact, a line in the log says how to fit it.
    """
    out = dict(controllers)
    for name, factory in controllers.items():
        twin = name + PLAIN_SUFFIX
        if registry.is_network(name):
            out[twin] = lambda p, f=factory, n=twin: PlainReconstructor(f(p), name=n)
            continue
        e = registry.entry(name)
        if models_dir is None or e is None or e.plain_artefact is None:
            continue
        path = Path(models_dir) / e.plain_artefact
        if path.is_file():
            inner = e.build(path, {"preset": preset})
            out[twin] = lambda p, f=inner, n=twin: PlainReconstructor(f(p), name=n)
        else:
            log.warning("no %s: %s does not exist (%s --out %s)", twin, path, e.plain_fit, path)
    return out


def run_points(controllers, preset: str = "medium", n_sims: int = 25, points=tuple(POINTS), **kw) -> xr.Dataset:
    """K Strehl of ``controllers`` at ``points`` (keys of :data:`POINTS`); dims (point,
    controller, sim)."""

    unknown = [p for p in points if p not in POINTS]
    if unknown:
        raise ValueError(f"points = {unknown} unknown; accepted: {', '.join(POINTS)}")
    if n_sims < 2:
        raise ValueError(f"n_sims = {n_sims} must be >= 2 for a confidence interval")
    parts = []
    for name in points:
        pt = POINTS[name]
        if pt["wind_multiplier"] == 1.0:
            p = E.experiment_preset(preset, n_sims=n_sims)
            ds = E.strehl_vs_magnitude(controllers, p, magnitudes=(pt["magnitude"],), **kw).squeeze("magnitude")
        else:
            p = E.experiment_preset(preset, sweep_sims=n_sims, sweep_magnitudes=(pt["magnitude"],),
                                    wind_multipliers=(pt["wind_multiplier"],))
            ds = E.wind_speed(controllers, p, **kw).squeeze(["magnitude", "wind_multiplier"])
        ds = ds[["strehl_k"]].drop_vars([c for c in ("magnitude", "wind_multiplier") if c in ds.coords])
        parts.append(ds.expand_dims(point=[name]))
    out = xr.concat(parts, dim="point", coords="minimal", compat="override")
    out["magnitude"] = ("point", [POINTS[p]["magnitude"] for p in points], {"units": "mag"})
    out["wind_multiplier"] = ("point", [POINTS[p]["wind_multiplier"] for p in points],
                              {"long_name": "factor on the base winds [5, 10, 25] m/s"})
    out.attrs.update({"preset": preset, "n_sims": int(n_sims), "what": WHAT})
    return out


def add_controllers(ds: xr.Dataset, controllers, check_factory, preset: str = "medium",
                    check: str = "integrator", **kw) -> xr.Dataset:
    """``ds`` (a :func:`run_points` result) with ``controllers`` run on its points and
    simulations and added along ``controller`` (replacing those of the same name), so that a
    network trained later joins the table without rerunning the others.

    ``check`` (a controller of ``ds``, built by ``check_factory`` and run again beside them) must
    come out bit for bit as ``ds`` holds it: the proof that the new runs are the same simulations, by the same code on
    the same kind of CPU (results are bit-identical on one CPU model, not across models).
    """
    have = [str(c) for c in ds.controller.values]
    if check not in have:
        raise ValueError(f"check = {check!r} is not a controller of the results ({', '.join(have)})")
    if check in controllers:
        raise ValueError(f"check = {check!r} is among the controllers to add; it is run again only to check")
    factories = dict(controllers)
    if not factories:
        raise ValueError("controllers is empty: nothing to add")
    points = tuple(str(p) for p in ds.point.values)
    new = run_points({check: check_factory, **factories}, preset, int(ds.attrs["n_sims"]), points, **kw)
    again, before = new.strehl_k.sel(controller=check).values, ds.strehl_k.sel(controller=check).values
    if not np.array_equal(again, before):
        worst = float(np.nanmax(np.abs(again - before)))
        raise ValueError(f"{check} run again differs from the results (by up to {worst:.3g} in K Strehl): they "
                         f"were run by other code or on another CPU model ({ds.attrs.get('cpu', 'not recorded')}); "
                         "rerun every controller instead")
    new = new.drop_sel(controller=[check])
    kept = ds.drop_sel(controller=[c for c in factories if c in have])
    out = xr.concat([kept, new], dim="controller", data_vars="minimal", coords="minimal", compat="override",
                    combine_attrs="override")
    idents = json.loads(ds.attrs.get("controllers_json", "{}"))
    idents.update({k: v for k, v in json.loads(new.attrs["controllers_json"]).items() if k != check})
    out.attrs["controllers_json"] = json.dumps(idents)
    out.attrs["what"] = WHAT  # what the table now holds, as a full run would say it
    log.info("added %s to the headline points (%s run again: the same bits)", ", ".join(factories), check)
    return out


@dataclass(frozen=True)
class PointReferences:
    """What a headline point's networks are measured against: the registry's gain references
    present (:func:`references`), the point's best linear predictor (the highest mean K
    Strehl among the linear predictors: what the networks' nonlinearity buys), and in how
    many of the ``n_sims`` simulations each of them lost lock (K Strehl < LOCK_STREHL; only
    those that did). Computed once per point, for the table, the gains and the cards."""

    point: str
    references: list[str]
    best_linear: str | None
    lost: dict[str, int]
    n_sims: int

    @property
    def columns(self) -> list[str]:
        """The references a gain is quoted against: the registry's, then the best linear."""
        return self.references + ([self.best_linear] if self.best_linear else [])


@dataclass(frozen=True)
class PointGain:
    """One network at one headline point: its per-simulation K Strehl and its paired gains
    (per simulation S/S_ref − 1, :class:`Stat`) against each of ``refs.columns``."""

    point: str
    network: str
    strehl_k: np.ndarray  # (sim,) fraction
    vs: dict[str, Stat]
    refs: PointReferences

    @property
    def best_linear(self) -> str | None:
        return self.refs.best_linear

    @property
    def lost(self) -> dict[str, int]:
        return self.refs.lost


def references(ds: xr.Dataset) -> list[str]:
    """The registry's gain references present in ``ds`` (integrator, optimised, linear, ...)."""
    ctrls = [str(c) for c in ds.controller.values]
    return [r for r in registry.names(gain_reference=True) if r in ctrls]


def point_references(ds: xr.Dataset) -> dict[str, PointReferences]:
    """:class:`PointReferences` of every point of ``ds``, keyed by point."""
    ctrls = [str(c) for c in ds.controller.values]
    refs = references(ds)
    linear = [c for c in registry.names("linear") if c in ctrls]
    out = {}
    for p in ds.point.values:
        sub = ds.strehl_k.sel(point=p)
        best = best_linear(linear, {c: float(sub.sel(controller=c).mean()) for c in linear})
        cols = refs + ([best] if best else [])
        # a reference below LOCK_STREHL in a simulation: a gain over it is a ratio to almost nothing
        lost = {r: k for r in cols if (k := int((sub.sel(controller=r).values < LOCK_STREHL).sum()))}
        out[str(p)] = PointReferences(str(p), refs, best, lost, int(sub.sizes["sim"]))
    return out


def point_gains(ds: xr.Dataset, networks=None, point_refs: dict[str, PointReferences] | None = None
                ) -> list[PointGain]:
    """Paired K-Strehl gains of ``networks`` (default: every network in ``ds`` and every
    controller through the plain pseudo-inverse) at each point of
    ``ds`` against the point's references (``point_refs``, by default :func:`point_references`
    of ``ds``). The one computation behind the headline table and the model cards."""
    ctrls = [str(c) for c in ds.controller.values]
    nets = [c for c in ctrls if registry.is_network(c) or c.endswith(PLAIN_SUFFIX)] if networks is None \
        else list(networks)
    out = []
    for p, refs in (point_references(ds) if point_refs is None else point_refs).items():
        sub = ds.strehl_k.sel(point=p)
        for c in nets:
            s = sub.sel(controller=c).values
            out.append(PointGain(p, c, s, {r: gain_over(s, sub.sel(controller=r).values) for r in refs.columns},
                                 refs))
    return out


@dataclass(frozen=True)
class SeedSpread:
    """The spread that training itself adds: one network trained with several seeds, at one
    point, against one reference. ``mean_gains``: each seed's paired gain (mean over the point's
    simulations, fractions), in ``members`` order."""

    point: str
    network: str
    members: tuple[str, ...]
    reference: str
    mean_gains: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.mean_gains))

    @property
    def lo(self) -> float:
        return float(np.min(self.mean_gains))

    @property
    def hi(self) -> float:
        return float(np.max(self.mean_gains))

    def text(self) -> str:
        return f"{100 * self.mean:+.1f} % [{100 * self.lo:+.1f}, {100 * self.hi:+.1f}]"


def seed_spread(gains: list[PointGain]) -> list[SeedSpread]:
    """:class:`SeedSpread` of every seed group
    (:func:`~aocompanion.paper.controllers.seed_groups`) among ``gains``, per point and
    reference column."""
    out = []
    for p in dict.fromkeys(g.point for g in gains):
        at = {g.network: g for g in gains if g.point == p}
        for base, members in registry.seed_groups(at).items():
            for r in at[base].refs.columns:
                out.append(SeedSpread(p, base, tuple(members), r, tuple(at[m].vs[r].mean for m in members)))
    return out


def gain_text(g: PointGain, r: str) -> str:
    """``g``'s gain over reference ``r`` as the model cards and the decision rule quote it: the
    gain's text and, over a reference that lost lock in some simulation, that it is the ratio of
    the means and in how many simulations the reference lost lock."""
    text = g.vs[r].text()
    return f"{text} (ratio of the means: {r} lost lock in {g.lost[r]} of {g.refs.n_sims})" if r in g.lost else text


def _lost_note(refs: PointReferences, r: str) -> str:
    """`` (lost lock in k of n simulations: gains over it are the ratio of the mean Strehls)`` or ""."""
    return (f" (lost lock in {refs.lost[r]} of {refs.n_sims} simulations: gains over it are the ratio of the "
            "mean Strehls)" if r in refs.lost else "")


def gains_table(ds: xr.Dataset) -> tuple[str, dict]:
    """Markdown table (one row per network and point) and the numbers as a dict."""
    refs = references(ds)
    has_linear = any(c in registry.names("linear") for c in map(str, ds.controller.values))
    heads = [f"vs {r}" for r in refs] + (["vs best linear"] if has_linear else [])
    lines = ["| point | network | mean K Strehl | " + " | ".join(heads) + " |", "|---|---|---|" + "---|" * len(heads)]
    values: dict = {}
    point_refs = point_references(ds)
    gains = point_gains(ds, point_refs=point_refs)
    for p, pr in point_refs.items():
        sub = ds.strehl_k.sel(point=p)
        ref_means = ", ".join(f"{r} {100 * float(sub.sel(controller=r).mean()):.1f} %{_lost_note(pr, r)}"
                              for r in refs)
        best = pr.best_linear
        if best:
            ref_means += f"; best linear: {best} {100 * float(sub.sel(controller=best).mean()):.1f} %"
        lines.append(f"| {p} | *references* | {ref_means} |" + " |" * len(heads))
        for g in (g for g in gains if g.point == p):
            values.setdefault(g.point, {})[g.network] = {
                "mean_strehl_k": float(np.mean(g.strehl_k)),
                **{f"gain_vs_{r}": v.as_dict() for r, v in g.vs.items()},
                **({"best_linear": best} if best else {})}
            lines.append(f"| {p} | {g.network} | {100 * float(np.mean(g.strehl_k)):.1f} % | "
                         + " | ".join(g.vs[r].text() for r in pr.columns) + " |")
    spreads = seed_spread(gains)
    if spreads:
        lines += ["", "Training-seed spread: each network trained with several seeds, the mean of the seeds' mean "
                      "gains [the lowest, the highest]:", "",
                  "| point | network | seeds | " + " | ".join(heads) + " |", "|---|---|---|" + "---|" * len(heads)]
        for p, pr in point_refs.items():
            for base in dict.fromkeys(sp.network for sp in spreads if sp.point == p):
                row = {sp.reference: sp for sp in spreads if sp.point == p and sp.network == base}
                members = next(iter(row.values())).members
                lines.append(f"| {p} | {base} | {len(members)} | " + " | ".join(row[r].text() for r in pr.columns) + " |")
                values[p][base]["seed_spread"] = {
                    "members": list(members),
                    **{f"gain_vs_{r}": {"mean": sp.mean, "lo": sp.lo, "hi": sp.hi, "per_seed": list(sp.mean_gains)}
                       for r, sp in row.items()}}
    return "\n".join(lines), values


def write_table(ds: xr.Dataset, out: Path, preset: str) -> str:
    """Write the headline table of ``ds`` beside ``out`` (``.md``) and return the table."""
    table, _ = gains_table(ds)
    out.with_suffix(".md").write_text(
        f"# Paired K-Strehl gains at the headline points, preset `{preset}`\n\n"
        f"{WHAT}\n\nMean and 95 % Student-t CI over {ds.attrs['n_sims']} paired simulations "
        f"(per simulation S_network / S_reference - 1; over a reference that lost lock in a simulation, the "
        f"ratio of the mean Strehls, S_network / S_reference - 1 of the means, with its linearised interval). "
        f"CPU: {ds.attrs['cpu']}.\n\n{table}\n")
    return table
