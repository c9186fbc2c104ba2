"""The verdict's decision rule, stated before the converged results (``docs/training.md``), and
its reading on a preset's results.

The rule: if no converged network's open-loop mirror error at magnitudes 14–16 falls below the
noise-aware linear predictor's, "the paper's recipe does not beat linear prediction in this
loop" stands, as a result on converged networks; if one does fall below, the claims are read on
it too, and the claims table says so.

"Falls below" is the paired comparison of ``02_training``
(:func:`aocompanion.paper.experiments.open_loop_comparison`): per simulation, the difference of
the mean phase variance the two predictions leave on the mirror, its 95 % Student-t interval over
the bin's simulations wholly below zero. An interval that straddles zero is a tie.

The claims themselves are about the paper's recipe and stay judged on the paper's networks
(:func:`aocompanion.paper.claims.paper_networks`). A network beyond that recipe that passes the
rule is read here at the headline points (``headline_points.nc``, the simulations of the
figures' magnitude-16 and fast-wind points), with claim 1's threshold applied to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.paper import controllers as registry
from aocompanion.paper.claims import PAPER_FAINT_GAIN, faint_gain_verdict, paper_networks
from aocompanion.paper.experiments import open_loop_comparison
from aocompanion.paper.headline_points import gain_text, point_gains
from aocompanion.zoo import shipped

REFERENCE = "linear_noise_aware"  # the strongest linear predictor of the open-loop table
FAINT_BIN = "14-16"               # R magnitudes, the noise-dominated end the paper's headline is at
OPEN_LOOP_FILE, POINTS_FILE = "02_training_open_loop.nc", "headline_points.nc"


@dataclass(frozen=True)
class RuleRow:
    """One network against :data:`REFERENCE` in the faint bin: its pooled RMS mirror error (nm)
    and the paired difference of the mirror phase variance (nm², mean and interval)."""

    network: str
    paper: bool
    rms_nm: float
    d_nm2: float
    lo_nm2: float
    hi_nm2: float

    @property
    def reading(self) -> str:
        """"below" (passes the rule), "above" or "tie"."""
        return "below" if self.hi_nm2 < 0 else ("above" if self.lo_nm2 > 0 else "tie")


@dataclass(frozen=True)
class RuleOutcome:
    """The rule on one preset's open-loop table: every network's :class:`RuleRow`, in the
    table's order, and the reference's pooled RMS (nm)."""

    reference: str
    bin: str
    reference_rms_nm: float
    n_sims: int
    rows: tuple[RuleRow, ...]
    # the paper's networks that have not converged, each with how its training ended ("epoch
    # cap", "not recorded", ...): the reading is then on those networks, not a converged result
    unconverged: tuple[tuple[str, str], ...] = ()

    @property
    def passing(self) -> tuple[str, ...]:
        return tuple(r.network for r in self.rows if r.reading == "below")

    @property
    def beyond_paper(self) -> tuple[str, ...]:
        """The passing networks that are not the paper's."""
        return tuple(r.network for r in self.rows if r.reading == "below" and not r.paper)

    @property
    def paper_passes(self) -> bool:
        """Whether one of the paper's networks falls below the reference."""
        return any(r.paper and r.reading == "below" for r in self.rows)

    def _grouped(self, names) -> list[str]:
        """``names`` with a network trained with several seeds named once, with how many of its
        seeds are among them."""
        groups = registry.seed_groups([r.network for r in self.rows])
        out, done = [], set()
        for n in names:
            base = next((b for b, members in groups.items() if n in members), None)
            if base is None:
                out.append(n)
            elif base not in done:
                done.add(base)
                k, total = sum(m in names for m in groups[base]), len(groups[base])
                out.append(f"{base} ({'each' if k == total else k} of its {total} training seeds)")
        return out

    def _how(self) -> str:
        return ", ".join(f"{n}: {e}" for n, e in self.unconverged)

    def verdict(self) -> str:
        paper = [r for r in self.rows if r.paper]
        if not paper:
            return (f"The open-loop table has none of the paper's networks ({', '.join(paper_networks())}): "
                    "the rule cannot be read on the paper's recipe.")
        beyond = self._grouped(self.beyond_paper)
        if self.paper_passes:
            text = (f"The paper's {', '.join(r.network for r in paper if r.reading == 'below')} falls below "
                    f"{self.reference} at magnitudes {self.bin}: the claims are read on "
                    f"{'networks' if self.unconverged else 'converged networks'} that beat linear prediction in open "
                    "loop" + (f", though not all of the paper's have converged ({self._how()})." if self.unconverged
                              else "."))
        elif not self.unconverged:
            text = (f"None of the paper's networks ({', '.join(r.network for r in paper)}) falls below {self.reference} "
                    f"at magnitudes {self.bin}: \"the paper's recipe does not beat linear prediction in this loop\" "
                    "stands, on converged networks.")
        else:
            text = (f"None of the paper's networks ({', '.join(r.network for r in paper)}) falls below {self.reference} "
                    f"at magnitudes {self.bin}, but not all of them have converged ({self._how()}): this reads the rule on "
                    "these networks, not on converged ones, and the verdict on the paper's recipe is left to a "
                    "preset whose networks converged.")
        if beyond:
            text += (f" Beyond the paper's recipe, {', '.join(beyond)} {'does' if len(beyond) == 1 else 'do'} fall below it; "
                     "the claims stay judged on the paper's networks, and the claims table reads "
                     f"{'it' if len(beyond) == 1 else 'them'} at the headline points.")
        return text


def outcome(ol: xr.Dataset, reference: str = REFERENCE, bin: str = FAINT_BIN,
            unconverged: dict[str, str] | None = None) -> RuleOutcome:
    """The rule on an open-loop table (``02_training_open_loop.nc``: ``wfe_rms_nm`` and the
    per-simulation ``sigma2_nm2``); ValueError when it lacks ``reference`` or ``bin``.
    ``unconverged``: network → how its training ended, for those of the table that have not
    converged (:func:`unconverged_networks`); only the paper's networks' count."""
    bins = [str(b) for b in ol.magnitude_bin.values]
    if bin not in bins:
        raise ValueError(f"bin = {bin!r} is not among the open-loop table's magnitude bins {bins}")
    cmp = open_loop_comparison(ol, reference).sel(magnitude_bin=bin)
    paper = paper_networks()
    rows = tuple(
        RuleRow(n, n in paper,
                float(ol.wfe_rms_nm.sel(predictor=n, magnitude_bin=bin)),
                float(cmp.d_sigma2_nm2.sel(predictor=n)), float(cmp.d_sigma2_lo_nm2.sel(predictor=n)),
                float(cmp.d_sigma2_hi_nm2.sel(predictor=n)))
        for n in map(str, ol.predictor.values) if n != reference and registry.is_network(n))
    unconverged = unconverged or {}
    late = tuple((r.network, unconverged[r.network]) for r in rows if r.paper and r.network in unconverged)
    return RuleOutcome(reference, bin, float(ol.wfe_rms_nm.sel(predictor=reference, magnitude_bin=bin)),
                       int(cmp.n_sims), rows, late)


def unconverged_networks(preset: str, networks) -> dict[str, str]:
    """Of ``networks``, those of ``preset`` whose training has not converged, each with how it
    ended (the training record of :func:`aocompanion.zoo.shipped.training_record`: the shipped
    entry's, or the run trained in this checkout's): a fixed epoch cap, a stop from outside, or
    no record at all."""
    out = {}
    for n in networks:
        rec = shipped.training_record(preset, n)
        if rec is None:
            out[n] = "no training record"
        elif not rec.get("converged"):
            out[n] = shipped.ENDED_BY.get(rec.get("ended_by"), "stopped before converging")
    return out


def _fmt(x: float) -> str:
    return f"{x:+.0f}"


def markdown(preset: str) -> str:
    """The rule, its reading on ``preset``'s open-loop table and, for each network beyond the
    paper's recipe that passes, its paired gains at the headline points with claim 1's threshold
    applied; "" when the preset has no open-loop table (``02_training`` not run)."""
    res = paths.results_dir(preset)
    if not (res / OPEN_LOOP_FILE).exists():
        return ""
    head = [f"## The decision rule (`{preset}`)", ""]
    with xr.open_dataset(res / OPEN_LOOP_FILE) as ol:
        try:
            ol = ol.load()
            nets = [n for n in map(str, ol.predictor.values) if n in paper_networks()]
            out = outcome(ol, unconverged=unconverged_networks(preset, nets))
        except ValueError as e:  # a table of before the rule (no per-simulation errors, no reference)
            return "\n".join(head + [f"Not read on `{OPEN_LOOP_FILE}`: {e}."]) + "\n"
    lines = head + [
             "Stated before the converged results: if no converged network's open-loop mirror error at magnitudes "
             f"{out.bin} falls below the noise-aware linear predictor's, \"the paper's recipe does not beat linear "
             "prediction in this loop\" stands; if one does, the claims are read on it too. \"Below\": the paired "
             "difference of the mirror phase variance, per simulation, has its 95 % interval over the bin's "
             f"{out.n_sims} simulations wholly under zero (`{OPEN_LOOP_FILE}`).", "",
             f"| network | the paper's | mirror error {out.bin}, nm | vs {out.reference} ({out.reference_rms_nm:.1f} nm), "
             "nm² | reading |", "|---|---|---|---|---|"]
    lines += [f"| {r.network} | {'yes' if r.paper else 'no'} | {r.rms_nm:.1f} | {_fmt(r.d_nm2)} "
              f"[{_fmt(r.lo_nm2)}, {_fmt(r.hi_nm2)}] | {r.reading} |" for r in out.rows]
    lines += ["", out.verdict()]
    if out.beyond_paper:
        # with every training seed of a passing network, those that did not pass too
        read = set(out.beyond_paper)
        for members in registry.seed_groups([r.network for r in out.rows]).values():
            if read & set(members):
                read |= set(members)
        lines += ["", _headline_reading(res / POINTS_FILE, [r.network for r in out.rows if r.network in read])]
    return "\n".join(lines) + "\n"


def _headline_reading(points: Path, networks: list[str]) -> str:
    """Markdown: ``networks`` at the headline points against every reference there, and claim 1's
    threshold on them at magnitude 16."""
    if not points.exists():
        return f"The headline points (`{POINTS_FILE}`) have not been run: no closed-loop reading of them yet."
    with xr.open_dataset(points) as ds:
        ds = ds.load()
    have = [n for n in networks if n in map(str, ds.controller.values)]
    if not have:
        return f"The headline points (`{POINTS_FILE}`) do not include {', '.join(networks)}."
    gains = point_gains(ds, networks=have)
    refs = list(dict.fromkeys(r for g in gains for r in g.refs.references))
    lines = ["| point | network | mean K Strehl | " + " | ".join(f"vs {r}" for r in refs) + " | vs best linear |",
             "|---|---|---|" + "---|" * (len(refs) + 1)]

    def cell(g, r: str) -> str:
        return gain_text(g, r) if r in g.vs else "—"

    for g in gains:
        best = f"{cell(g, g.best_linear)} ({g.best_linear})" if g.best_linear else "—"
        lines.append(f"| {g.point} | {g.network} | {100 * float(np.mean(g.strehl_k)):.1f} % | "
                     + " | ".join(cell(g, r) for r in refs) + f" | {best} |")
    faint = {g.network: g.vs["integrator"] for g in gains if g.point == "mag16" and "integrator" in g.vs}
    # a network trained with several seeds is read once, with its seeds' spread
    groups = registry.seed_groups(faint)
    replicas = {m for base, members in groups.items() for m in members if m != base}
    notes = []
    for name, s in faint.items():
        if name in replicas:
            continue
        note = (f"On {name}, claim 1's rule (gain over the integrator at magnitude 16, the paper's "
                f"> {100 * PAPER_FAINT_GAIN:.0f} %) reads **{faint_gain_verdict(s)}** ({s.text()})")
        if name in groups:
            seeds = [faint[m] for m in groups[name]]
            verdicts = sorted({faint_gain_verdict(v) for v in seeds})
            note += (f"; over its {len(seeds)} training seeds the mean gain runs from "
                     f"{100 * min(v.mean for v in seeds):+.1f} to {100 * max(v.mean for v in seeds):+.1f} %, "
                     + ("every seed reading the same" if len(verdicts) == 1 else
                        f"the seeds reading {' and '.join(f'**{v}**' for v in verdicts)}"))
        notes.append(note)
    return ("\n".join(lines) + ("\n\n" + ". ".join(notes) + "." if notes else ""))
