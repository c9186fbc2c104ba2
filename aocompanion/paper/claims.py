"""A verdict on each of the paper's eleven claims, computed from a preset's results files.

Every claim is one function ``claim_NN_*(preset) -> Verdict`` that reads the netCDF files the
figure notebooks wrote under :func:`aocompanion.artefacts.paths.results_dir` (and, for the speed claim,
``results/bench/infer.json``, shared by all presets). Nothing is simulated here.

Statistics
----------
All comparisons are *paired*: every controller ran on the same simulations (same seeds, so the
same atmosphere and the same noise draws where the controller makes the same measurement). The
arithmetic is :mod:`aocompanion.paper.statistics`'s.

* paired gain of A over B: per simulation ``S_A / S_B − 1`` (K-band Strehl), then the mean and
  a 95 % Student-t confidence interval over simulations, ``mean ± t(0.975, n−1) · sd / √n``
  (``sd`` with ``ddof=1``). Differences of gains, of Strehl drops and of residual variances are
  handled the same way, per simulation first.
* "significantly positive": the CI's lower bound is > 0 (negative: its upper bound < 0).
  Where a claim combines several conditions (claims 2, 4, 5 and 6), each is significant only
  after the Holm–Bonferroni correction over that claim's family of conditions
  (``statistics.holm_positive``, one-sided at the intervals' 2.5 %), so "partly" (any of them)
  is not a multiple-comparisons artefact.
* with a single simulation (single-run figures, the smoke preset) there is no CI: the text
  says "n=1, no CI", "significant" falls back to the sign of the point estimate, and each
  reason says that the verdict rests on signs only.
* the high-gain guard (claims 4, 5 and 10): persistence is the integrator at gain 1, and a
  higher gain alone beats the gain-0.35 integrator where servo lag dominates. A network's gain
  there counts as prediction only where it is also significantly above the optimised-gain
  integrator and persistence (those of them the results hold; ``HIGH_GAIN_BASELINES``).
* a gain over a POL integrator that has lost lock (its mean K Strehl < ``LOCK_STREHL`` = 0.1)
  says nothing about prediction; such points are named and left out where a rule says so. The
  gain over ``integrator_paper``, which may lose lock in some of a point's simulations, is the
  ratio of the mean Strehls there (``statistics.gain_over``), not the mean of the ratios.

"The networks" are ``dense`` and ``lstm`` (both trained with the adversarial prior). A claim
about *a network* is judged on the one fixed in advance for its magnitude (``judged_network``:
the ConvLSTM where servo lag dominates, the dense CNN where noise does, as the paper assigns
them), never the better of the two after the fact; a claim about *the networks* needs both. Each function's docstring says which, and gives its rule.

Verdicts: ``holds`` / ``partly`` / ``does not hold``, or ``not run`` when the results file (or
the controller or point a claim needs) is missing. The rules, in short (details per function):

====  ==========================================================================================
 1    the dense network's gain over the integrator at mag 16: CI low ≥ +55 % holds; significantly
      > 0 partly; else does not hold. The ceiling (the oracle's gain) is named; where it is
      below +55 % the claim is "not reachable as stated" and read on the removable share.
 2    per magnitude with the integrator in lock, the judged network's gain significantly > 0:
      at all holds, at some partly, at none does not hold.
 3    residual-variance improvement over the integrator, first vs last quarter after the switch:
      no-prior network's improvement significantly shrinks while the prior network's does not
      (or significantly less) → holds (both pairs, every magnitude); a time trend somewhere or
      no-prior worse overall → partly; else does not hold.
 4    wind ×1 vs the largest multiplier with the integrator in lock, mag 8, both networks: gain
      significantly larger there (and the network significantly above the high-gain baselines
      there: the guard below) AND the network's Strehl drops significantly less than the
      integrator's → holds (all four); any of the four → partly; none → does not hold.
 5    as 4 with r0: the largest r0 vs the smallest with the integrator in lock.
 6    both networks' gains over the integrator at mags 8 and 16 under changing wind: all
      significantly > 0 holds, some partly, none does not hold.
 7    6 layers (16) vs 3 layers (12), margin 1 pp: dense keeps its gain (≥ 3-layer gain − 1 pp
      at every magnitude) AND the LSTM loses some (> 1 pp at some magnitude) but stays at the
      integrator's level (gain ≥ −1 pp everywhere) → holds; one of the two → partly; neither →
      does not hold.
 8    per network and magnitude, spread of the per-L0 mean gains < 2 pp: everywhere holds;
      else, where larger, the extreme L0s' gain difference not significant → partly; else does
      not hold.
 9    PSD ratio net/integrator inside the control radius; mag 8: mean log ratio in a ±20° wedge
      along the wind < 0 and < that across it; mag 16: ratio < 1 over ≥ 80 % of the pixels;
      all (network, direction, magnitude) holds, some partly, none does not hold.
10    lstm/dense − 1: > 0 at (mag 8, fastest wind; the LSTM also above the high-gain baselines
      there) and < 0 at mag 16 (×1), both significant holds, one partly, none does not hold.
11    paper-width dense model, batch 1, rate 1000 / p99 ms on the CPU: fastest runtime AND eager
      fp32 on 1 thread ≥ 200 Hz holds; fastest only partly; none does not hold.
====  ==========================================================================================
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.paper import controllers
from aocompanion.paper.error_budget import removable_share
from aocompanion.paper.statistics import (
    CONFIDENCE,
    LOCK_STREHL,
    NO_CI,
    Stat,
    best_linear,
    gain_over,
    highest,
    holm_positive,
    paired_difference,
    paired_gain,
    relative_gain,
)

log = logging.getLogger(__name__)

VERDICTS = ("holds", "partly", "does not hold", "not run")


def paper_networks() -> tuple[str, ...]:
    """The paper's two networks (dense CNN, ConvLSTM), whose claims are judged: the registry's."""
    return controllers.names("network", paper=True)


def linear_controllers() -> tuple[str, ...]:
    """The linear predictors among which a point's best linear predictor is taken: the registry's."""
    return controllers.names("linear")


FAINT_MAGNITUDE = 16.0
BRIGHT_MAGNITUDE = 8.0
PAPER_FAINT_GAIN = 0.55  # "> 55 %" at magnitude 16
PAPER_INTEGRATOR_FAINT_STREHL = 0.42  # the paper's integrator at magnitude 16 (its Fig. 7)
LAYERS_MARGIN = 0.01  # 1 percentage point of gain: claim 7
L0_TOLERANCE = 0.02  # 2 percentage points of gain spread across L0: claim 8
PSD_WEDGE_DEG = 20.0  # half-width of the along/across wedges: claim 9
PSD_FAINT_FRACTION = 0.8  # share of control-radius pixels improved at mag 16: claim 9
RATE_HZ = 200.0  # claim 11

INFER_JSON = ("results", "bench", "infer.json")


# --------------------------------------------------------------------------------------------
# the verdict

@dataclass(frozen=True)
class Verdict:
    """One claim's outcome on one preset.

    number : 1..11; claim : short text; paper : the paper's number or statement;
    ours : our numbers as text (paired gains with 95 % CIs; where no number has an interval,
    "n=1, no CI" is said once in front); verdict : one of ``VERDICTS``; reason : one sentence
    generated from the numbers; values : the raw numbers (JSON-able after ``_jsonable``);
    ceiling : what any controller could gain at the claim's deciding point, as text (the
    zero-lag, noise-free oracle's paired gain over the integrator, and the share of the
    removable error each network removes; :func:`_ceiling`), "" where the results lack it.
    """

    number: int
    claim: str
    paper: str
    ours: str
    verdict: str
    reason: str
    values: dict = field(default_factory=dict)
    ceiling: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ours", _compact(self.ours))
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict {self.verdict!r} is not one of {VERDICTS}")
        if not 1 <= self.number <= 11:
            raise ValueError(f"claim number {self.number} outside 1..11")


def _verdict_of(n_true: int, n_all: int) -> str:
    """All conditions met → holds, some → partly, none → does not hold."""
    if n_all and n_true == n_all:
        return "holds"
    return "partly" if n_true else "does not hold"


def _ci_note(n: int) -> str:
    return " (n=1, no CI: the verdict rests on signs only)" if n == 1 else ""


# --------------------------------------------------------------------------------------------
# reading the results

def _results_dir(preset: str) -> Path | None:
    """Where ``paths.results_dir(preset)`` points, without creating it (reading the verdicts
    of a preset never run must leave no empty directory behind); None for an unknown preset."""
    try:
        return paths.results_dir(preset, create=False)
    except ValueError:
        return None


def _load(preset: str, name: str) -> xr.Dataset | None:
    d = _results_dir(preset)
    if d is None:
        return None
    p = d / f"{name}.nc"
    if not p.exists():
        return None
    ds = xr.load_dataset(p, engine="h5netcdf")
    if "sim" not in ds.dims:  # single runs: one simulation, a scalar ``sim`` coordinate
        ds = ds.drop_vars("sim", errors="ignore").expand_dims("sim")
    return ds


def _controllers(ds: xr.Dataset) -> list[str]:
    return [str(c) for c in ds.controller.values]


def _has(ds: xr.Dataset, dim: str, value: float) -> bool:
    return dim in ds.coords and bool(np.isclose(ds[dim].values, value).any())


def _strehl(ds: xr.Dataset, controller: str, **sel) -> np.ndarray:
    """K Strehl per simulation of ``controller`` at the point ``sel`` (a 1-d array over sim)."""
    da = ds["strehl_k"].sel(controller=controller, **sel)
    if da.dims != ("sim",):
        raise ValueError(f"strehl_k at {controller}, {sel} has dims {da.dims}; expected ('sim',)")
    return np.asarray(da.values, dtype=float)


def _not_run(number: int, claim: str, paper: str, why: str) -> Verdict:
    return Verdict(number, claim, paper, "—", "not run", why, {})


def _missing(preset: str, name: str) -> str:
    d = _results_dir(preset)
    if d is None:
        return f"preset {preset!r} is unknown to aocompanion.artefacts.paths"
    return f"{name}.nc not found in {paths.in_project(d)}"


def _nets(ds: xr.Dataset) -> list[str]:
    return [c for c in paper_networks() if c in _controllers(ds)]


def _photons(ds: xr.Dataset, **sel) -> float | None:
    if "photons_per_subap" not in ds.coords:
        return None
    v = ds["photons_per_subap"]
    v = v.sel({k: x for k, x in sel.items() if k in v.dims})
    return float(np.asarray(v.values).ravel()[0])


def _join(parts) -> str:
    return "; ".join(p for p in parts if p)


def _compact(ours: str) -> str:
    """Say "n=1, no CI" once, in front, rather than after every number."""
    if ours.count(NO_CI) > 1:
        return "n=1, no CI: " + ours.replace(NO_CI, "")
    return ours


# --------------------------------------------------------------------------------------------
# the claims

C1 = (">55 % K-Strehl gain over the classical loop at magnitude 16",
      "> 55 % relative K-band Strehl gain over the POL integrator at NGS mag 16 (abstract)")


def _ceiling(ds: xr.Dataset, nets, **at) -> tuple[Stat | None, dict[str, float], str]:
    """The reachable ceiling at ``at``: the oracle's paired gain over the integrator (the most
    any predictor of this loop could gain: zero lag, no noise) and, per network, the share of
    the removable error it removes, (S − S_int) / (S_fit − S_int) on mean K Strehl, S_fit the
    DM fitting limit (``dm-best-fit``; the oracle where the results predate it). (None, {}, "")
    without an oracle."""
    ctrls = _controllers(ds)
    if "oracle" not in ctrls or "integrator" not in ctrls:
        return None, {}, ""
    s_int = _strehl(ds, "integrator", **at)
    oracle = paired_gain(_strehl(ds, "oracle", **at), s_int)
    top = "dm-best-fit" if "dm-best-fit" in ctrls else "oracle"
    s_top = float(_strehl(ds, top, **at).mean())
    share = {c: removable_share(float(_strehl(ds, c, **at).mean()), float(s_int.mean()), s_top) for c in nets}
    text = (f"oracle {oracle.text()} over the integrator; removed share of the removable error "
            f"(to {'the DM fitting limit' if top == 'dm-best-fit' else 'the oracle'}): "
            + ", ".join(f"{c} {v:+.2f}" for c, v in share.items()))
    return oracle, share, text


# The network each "a network" claim is judged on, fixed in advance from the paper's own
# statement (abstract, conclusions): the ConvLSTM where servo lag dominates, the dense CNN where
# noise does. Our integrator's error budget (19_error_budget, winds x 1: temporal 366 nm^2 at
# every magnitude; noise 219 nm^2 at magnitude 10, 944 at 12) puts the crossover between
# magnitudes 10 and 12; it depends on the loop, not on any network's result.
SERVO_LAG_BELOW_MAGNITUDE = 11.0


def judged_network(magnitude: float) -> str:
    """The paper's network a claim about *a network* is judged on at ``magnitude``:
    ``lstm`` below :data:`SERVO_LAG_BELOW_MAGNITUDE` (servo lag dominates), ``dense`` above."""
    return "lstm" if magnitude < SERVO_LAG_BELOW_MAGNITUDE else "dense"


def _judged(nets: list[str], magnitude: float) -> tuple[str, str]:
    """(the network to judge at ``magnitude``, a note when the results lack it and the other
    one stands in)."""
    fixed = judged_network(magnitude)
    if fixed in nets:
        return fixed, ""
    return nets[0], f" ({fixed}, the network fixed for this magnitude, is not in the results; {nets[0]} stands in)"


def _integrator_like_papers(ds: xr.Dataset, net: str) -> dict | None:
    """Where our integrator's mean K Strehl falls to the paper's integrator's at magnitude 16
    (:data:`PAPER_INTEGRATOR_FAINT_STREHL`): the magnitude, interpolated linearly between the
    simulated ones, and ``net``'s paired gain at the nearest simulated magnitude. None when the
    integrator never falls that low in the results, or ``net`` is missing."""
    if net not in _controllers(ds) or "magnitude" not in ds.dims or ds.sizes["magnitude"] < 2:
        return None
    mags = np.sort(ds.magnitude.values.astype(float))
    s = np.array([float(_strehl(ds, "integrator", magnitude=m).mean()) for m in mags])
    below = np.nonzero(s <= PAPER_INTEGRATOR_FAINT_STREHL)[0]
    if below.size == 0 or below[0] == 0:
        return None
    i = below[0]  # first magnitude at or below the paper's Strehl; interpolate from the one before
    m42 = mags[i - 1] + (s[i - 1] - PAPER_INTEGRATOR_FAINT_STREHL) / (s[i - 1] - s[i]) * (mags[i] - mags[i - 1])
    near = float(mags[np.argmin(np.abs(mags - m42))])
    gain = paired_gain(_strehl(ds, net, magnitude=near), _strehl(ds, "integrator", magnitude=near))
    return {"magnitude_interpolated": float(m42), "magnitude": near, "integrator_strehl": float(
        _strehl(ds, "integrator", magnitude=near).mean()), "gain": gain}


def faint_gain_verdict(gain: Stat) -> str:
    """Claim 1's rule on a network's paired gain over the integrator at magnitude 16: its CI
    lower bound (n = 1: the estimate) ≥ :data:`PAPER_FAINT_GAIN` holds; significantly > 0
    partly; else does not hold."""
    if (gain.lo if gain.has_ci else gain.mean) >= PAPER_FAINT_GAIN:
        return "holds"
    return "partly" if gain.positive else "does not hold"


def claim_01_faint_gain(preset: str) -> Verdict:
    """Claim 1, *a network*: the dense CNN decides (fixed in advance: :func:`judged_network`;
    the paper assigns the noise-dominated faint end to its feed-forward model).

    Paired gain over ``integrator`` at magnitude 16 (``11_strehl_vs_magnitude``).
    holds: its CI lower bound ≥ +55 %; partly: significantly > 0 but not that large;
    does not hold: the CI includes 0 or lies below (n = 1: the point estimate's sign/size).
    Also reported (not used in the verdict): the gains over ``integrator_opt`` and over the
    best linear predictor at that point (the one of ``linear_controllers()`` with the highest
    mean Strehl).
    """
    ds = _load(preset, "11_strehl_vs_magnitude")
    if ds is None:
        return _not_run(1, *C1, _missing(preset, "11_strehl_vs_magnitude"))
    nets = _nets(ds)
    if not nets or "integrator" not in _controllers(ds) or not _has(ds, "magnitude", FAINT_MAGNITUDE):
        return _not_run(1, *C1, "11_strehl_vs_magnitude lacks magnitude 16, the integrator or a network")
    at = {"magnitude": FAINT_MAGNITUDE}
    s_int = _strehl(ds, "integrator", **at)
    g = {c: paired_gain(_strehl(ds, c, **at), s_int) for c in nets}
    best, stand_in = _judged(nets, FAINT_MAGNITUDE)
    b = g[best]
    vs_opt = ({c: paired_gain(_strehl(ds, c, **at), _strehl(ds, "integrator_opt", **at)) for c in nets}
              if "integrator_opt" in _controllers(ds) else {})
    lin = [c for c in linear_controllers() if c in _controllers(ds)]
    best_lin = best_linear(lin, lambda c: _strehl(ds, c, **at).mean())
    vs_lin = {c: paired_gain(_strehl(ds, c, **at), _strehl(ds, best_lin, **at)) for c in nets} if best_lin else {}
    verdict = faint_gain_verdict(b)
    ceiling, share, ceiling_text = _ceiling(ds, nets, **at)
    # the paper's classical loop: the plain pseudo-inverse integrator, where the results have it
    # (it may lose lock in some simulations: gain_over then takes the ratio of the means)
    vs_paper = ({c: gain_over(_strehl(ds, c, **at), _strehl(ds, "integrator_paper", **at)) for c in nets}
                if "integrator_paper" in _controllers(ds) else {})
    # where our integrator is as good as the paper's at magnitude 16 (42 % K Strehl)
    like_paper = _integrator_like_papers(ds, best)
    # the paper's number is out of reach when even the oracle's gain stays below it
    unreachable = ceiling is not None and (ceiling.hi if ceiling.has_ci else ceiling.mean) < PAPER_FAINT_GAIN
    lock = float(s_int.mean())
    ph = _photons(ds, **at)
    lost = f", a loop that has lost lock (mean Strehl {100 * lock:.1f} %)" if lock < LOCK_STREHL else ""
    what = {"holds": f"reaches the paper's {100 * PAPER_FAINT_GAIN:.0f} %",
            "partly": f"is significantly positive but below the paper's {100 * PAPER_FAINT_GAIN:.0f} %",
            "does not hold": "is not significantly positive"}[verdict]
    reach = (f" Not reachable as stated in this loop: the zero-lag, noise-free oracle gains only "
             f"{ceiling.text()} over this integrator at mag 16, below the paper's "
             f"{100 * PAPER_FAINT_GAIN:.0f} %; judged on the removable error instead, {best} removes "
             f"{share[best]:+.2f} of it ({'some' if b.positive else 'none'})." if unreachable else "")
    reason = (f"The judged network ({best}, fixed in advance for the noise-dominated faint end{stand_in}) "
              f"gains {b.text()} over the integrator at mag 16"
              f"{f' ({ph:.2f} photons/subap/frame)' if ph is not None else ''}{lost}, which {what}"
              f"{_ci_note(b.n)}.{reach}")
    paper_txt = ""
    if vs_paper:
        s_paper = _strehl(ds, "integrator_paper", **at)
        n_lost = int((s_paper < LOCK_STREHL).sum())
        how = (f"; it lost lock in {n_lost} of {s_paper.size} simulations, so the gain is the ratio of the mean "
               "Strehls" if vs_paper[best].kind == "ratio of means" else "")
        paper_txt = (f" Against the paper's kind of classical loop (integrator_paper, the plain pseudo-inverse: "
                     f"{100 * float(s_paper.mean()):.1f} % K Strehl here against our integrator's {100 * lock:.1f} %"
                     f"{how}), {best} gains {vs_paper[best].text()}.")
    if like_paper:
        paper_txt += (f" Our integrator falls to the paper's {100 * PAPER_INTEGRATOR_FAINT_STREHL:.0f} % at magnitude "
                      f"≈ {like_paper['magnitude_interpolated']:.1f}; at {like_paper['magnitude']:g}, the nearest "
                      f"simulated, {best} gains {like_paper['gain'].text()} over it.")
    reason += paper_txt
    ours = _join([", ".join(f"{c} {g[c].text()}" for c in nets),
                  ("vs integrator_paper" + (" (ratio of the means)" if vs_paper[best].kind == "ratio of means" else "")
                   + ": " + ", ".join(f"{c} {vs_paper[c].text()}" for c in nets)) if vs_paper else "",
                  ("vs integrator_opt: " + ", ".join(f"{c} {vs_opt[c].text()}" for c in nets)) if vs_opt else "",
                  (f"vs best linear ({best_lin}): " + ", ".join(f"{c} {vs_lin[c].text()}" for c in nets)) if vs_lin else ""])
    values = {"magnitude": FAINT_MAGNITUDE, "photons_per_subap": ph, "n_sims": b.n, "judged": best,
              "better_after_the_fact": highest(nets, lambda c: g[c].mean),
              "integrator_mean_strehl": lock, "threshold": PAPER_FAINT_GAIN,
              "gain_vs_integrator": {c: g[c].as_dict() for c in nets},
              "gain_vs_integrator_opt": {c: v.as_dict() for c, v in vs_opt.items()},
              "best_linear": best_lin, "gain_vs_best_linear": {c: v.as_dict() for c, v in vs_lin.items()},
              "ceiling_gain_oracle_vs_integrator": None if ceiling is None else ceiling.as_dict(),
              "removable_share": share, "reachable": None if ceiling is None else not unreachable,
              "gain_vs_integrator_paper": {c: v.as_dict() for c, v in vs_paper.items()},
              "where_integrator_is_papers": None if not like_paper else
              {**like_paper, "gain": like_paper["gain"].as_dict()}}
    return Verdict(1, *C1, ours, verdict, reason, values, ceiling_text)


C2 = ("gains at every magnitude, bright stars included (servo lag)",
      "Strehl improved at all NGS magnitudes, also bright ones where servo lag and aliasing dominate (Fig. 7)")


def claim_02_every_magnitude(preset: str) -> Verdict:
    """Claim 2, *a network*: at each magnitude the network fixed in advance for it decides
    (:func:`judged_network`: the ConvLSTM where servo lag dominates, the dense CNN where noise
    does), not the better of the two after the fact.

    Per magnitude of ``11_strehl_vs_magnitude`` where the integrator keeps lock (mean Strehl
    ≥ 0.1): is the judged network's paired gain over ``integrator`` significantly > 0?
    holds: at all those magnitudes; partly: at some; does not hold: at none. The magnitudes
    where it fails and those left out (lost lock) are listed.
    """
    ds = _load(preset, "11_strehl_vs_magnitude")
    if ds is None:
        return _not_run(2, *C2, _missing(preset, "11_strehl_vs_magnitude"))
    nets = _nets(ds)
    if not nets or "integrator" not in _controllers(ds):
        return _not_run(2, *C2, "11_strehl_vs_magnitude lacks the integrator or a network")
    per, fails, lost = {}, [], []
    for m in ds.magnitude.values.tolist():
        s_int = _strehl(ds, "integrator", magnitude=m)
        if s_int.mean() < LOCK_STREHL:
            lost.append(m)
            continue
        g = {c: paired_gain(_strehl(ds, c, magnitude=m), s_int) for c in nets}
        best, _ = _judged(nets, m)
        per[m] = (best, g[best])
    sig = holm_positive({m: st for m, (_, st) in per.items()})  # over the magnitudes
    fails = [m for m in per if not sig[m]]
    n_ok = len(per) - len(fails)
    verdict = _verdict_of(n_ok, len(per)) if per else "not run"
    n = next(iter(per.values()))[1].n if per else ds.sizes["sim"]
    fmt = ", ".join(f"{m:g}" for m in fails) or "none"
    reason = (f"The judged network's gain (lstm below mag {SERVO_LAG_BELOW_MAGNITUDE:g}, dense above: fixed in "
              f"advance) is significantly positive (Holm-corrected over the magnitudes) at {n_ok} of {len(per)} magnitudes "
              f"with the integrator in lock (fails at: {fmt})"
              f"{'; left out, integrator lost lock: ' + ', '.join(f'{m:g}' for m in lost) if lost else ''}"
              f"{_ci_note(n)}.")
    ours = "; ".join(f"m{m:g} {b} {st.text()}" for m, (b, st) in per.items())
    values = {"n_sims": n, "per_magnitude": {f"{m:g}": {"judged": b, **st.as_dict()} for m, (b, st) in per.items()},
              "fails": fails, "lost_lock": lost}
    return Verdict(2, *C2, ours, verdict, reason, values)


C3 = ("without the adversarial prior the closed loop loses its improvement over time",
      "the LSTM without the GAN prior cannot sustain its improvement over many iterations; with it, it does (Fig. 6)")


def claim_03_prior(preset: str) -> Verdict:
    """Claim 3, *the networks*: every (network, network_noprior) pair present decides.

    ``10_prior_effect``: improvement over the integrator per frame = integrator rms² − net
    rms² (nm²); per simulation its mean over the first and the last quarter of the frames
    after ``switch_frame``; drop = first − last. Per pair and magnitude:

    * time trend: the no-prior network's drop is significantly > 0, and the prior network's
      is not (or the no-prior drop exceeds the prior drop significantly, paired);
    * worse overall: the prior network's improvement over all frames after the switch exceeds
      the no-prior network's significantly.

    A pair holds when the time trend appears at every magnitude, is partly when a trend or
    "worse overall" appears somewhere, else does not hold. holds: every pair holds; partly:
    some pair holds or is partly; does not hold: otherwise. The run length is in the reason.
    """
    name = "10_prior_effect"
    ds = _load(preset, name)
    if ds is None:
        return _not_run(3, *C3, _missing(preset, name))
    ctrls = _controllers(ds)
    pairs = [(c, f"{c}_noprior") for c in ("lstm", "dense") if c in ctrls and f"{c}_noprior" in ctrls]
    if not pairs or "integrator" not in ctrls or "rms_nm" not in ds:
        return _not_run(3, *C3, f"{name} lacks the integrator, rms_nm or a (network, network_noprior) pair")
    sw = int(ds.attrs.get("switch_frame", 0))
    after = ds["rms_nm"].sel(frame=ds.frame >= sw)
    nf = after.sizes["frame"]
    q = max(1, nf // 4)
    var_int = after.sel(controller="integrator") ** 2

    def windows(c):
        imp = (var_int - after.sel(controller=c) ** 2).transpose("magnitude", "sim", "frame").values.astype(float)
        return imp[..., :q].mean(-1), imp[..., nf - q:].mean(-1), imp.mean(-1)  # [magnitude, sim]

    mags = ds.magnitude.values.tolist()
    pair_verdicts, values, texts = [], {"frames_after_switch": nf, "quarter_frames": q, "switch_frame": sw,
                                        "n_sims": int(ds.sizes["sim"]), "pairs": {}}, []
    for net, nop in pairs:
        (e_p, l_p, w_p), (e_n, l_n, w_n) = windows(net), windows(nop)
        trends = worse = 0
        pv = {}
        for i, m in enumerate(mags):
            drop_n, drop_p = paired_difference(e_n[i], l_n[i]), paired_difference(e_p[i], l_p[i])
            rel = paired_difference(e_n[i] - l_n[i], e_p[i] - l_p[i])
            overall = paired_difference(w_p[i], w_n[i])
            trend = drop_n.positive and (not drop_p.positive or rel.positive)
            trends += trend
            worse += overall.positive
            pv[f"{m:g}"] = {"drop_noprior_nm2": drop_n.as_dict(), "drop_prior_nm2": drop_p.as_dict(),
                            "drop_difference_nm2": rel.as_dict(), "prior_minus_noprior_nm2": overall.as_dict(),
                            "early_noprior_nm2": float(e_n[i].mean()), "late_noprior_nm2": float(l_n[i].mean()),
                            "early_prior_nm2": float(e_p[i].mean()), "late_prior_nm2": float(l_p[i].mean()),
                            "trend": bool(trend), "worse_overall": bool(overall.positive)}
            texts.append(f"m{m:g}: {nop} drop {drop_n.text(1, ' nm²', 0)} vs {net} {drop_p.text(1, ' nm²', 0)}")
        v = "holds" if trends == len(mags) else ("partly" if trends or worse else "does not hold")
        pair_verdicts.append(v)
        values["pairs"][net] = {"verdict": v, "trend_magnitudes": trends, "worse_overall_magnitudes": worse,
                                "per_magnitude": pv}
    verdict = ("holds" if all(v == "holds" for v in pair_verdicts)
               else "partly" if any(v in ("holds", "partly") for v in pair_verdicts) else "does not hold")
    sig = "significant " if int(ds.sizes["sim"]) > 1 else ""
    summary = ", ".join(f"{net}: {values['pairs'][net]['trend_magnitudes']} of {len(mags)} magnitudes with a "
                        f"{sig}loss over time without the prior, "
                        f"{values['pairs'][net]['worse_overall_magnitudes']} worse overall" for net, _ in pairs)
    reason = (f"Over {nf} frames after the switch (quarters of {q} frames; the paper's runs are longer), "
              f"{summary}{_ci_note(int(ds.sizes['sim']))}.")
    return Verdict(3, *C3, "; ".join(texts), verdict, reason, values)


def _sweep(ds: xr.Dataset, coord: str, ref: float, stress: float, mag: float, nets: list[str]) -> dict:
    """Per network at ``mag``: gain over the integrator at ``ref`` and ``stress``, the gain's
    paired change (stress − ref) and the integrator's minus the network's Strehl drop."""
    si_r = _strehl(ds, "integrator", magnitude=mag, **{coord: ref})
    si_s = _strehl(ds, "integrator", magnitude=mag, **{coord: stress})
    out = {}
    for c in nets:
        sn_r = _strehl(ds, c, magnitude=mag, **{coord: ref})
        sn_s = _strehl(ds, c, magnitude=mag, **{coord: stress})
        g_r, g_s = relative_gain(sn_r, si_r), relative_gain(sn_s, si_s)
        out[c] = {"gain_ref": Stat.of(g_r), "gain_stress": Stat.of(g_s), "gain_change": paired_difference(g_s, g_r),
                  "drop_advantage": paired_difference(si_r - si_s, sn_r - sn_s),
                  "strehl_ref": float(sn_r.mean()), "strehl_stress": float(sn_s.mean())}
    out["integrator"] = {"strehl_ref": float(si_r.mean()), "strehl_stress": float(si_s.mean())}
    return out


def _stress_point(ds: xr.Dataset, coord: str, mag: float, order: list[float]) -> tuple[float | None, list[float]]:
    """The last value of ``order`` at which the integrator keeps lock at ``mag``, and those skipped."""
    skipped = []
    for v in reversed(order[1:]):
        if _strehl(ds, "integrator", magnitude=mag, **{coord: v}).mean() >= LOCK_STREHL:
            return v, skipped
        skipped.append(v)
    return None, skipped


# High-gain baselines: a gain over the gain-0.35 integrator that these match is what a higher
# loop gain buys (persistence is the integrator at gain 1), not prediction.
HIGH_GAIN_BASELINES = ("integrator_opt", "persistence")


def _prediction_guard(ds: xr.Dataset, net: str, **at) -> tuple[bool | None, str]:
    """Does ``net`` beat every high-gain baseline present at ``at``, significantly (sign with
    n = 1)? (None, "") when ``ds`` has none of them; else (beats all, text of the gains)."""
    present = [b for b in HIGH_GAIN_BASELINES if b in _controllers(ds)]
    if not present:
        return None, ""
    gains = {b: paired_gain(_strehl(ds, net, **at), _strehl(ds, b, **at)) for b in present}
    return all(g.positive for g in gains.values()), ", ".join(f"vs {b} {g.text()}" for b, g in gains.items())


def _sweep_claim(number: int, texts: tuple[str, str], preset: str, name: str, coord: str,
                 ascending: bool, label: str) -> Verdict:
    """Claims 4 and 5: the reference point is the mildest value of ``coord`` (first of the
    order), the stress point the harshest one at which the integrator keeps lock at mag 8."""
    ds = _load(preset, name)
    if ds is None:
        return _not_run(number, *texts, _missing(preset, name))
    nets = _nets(ds)
    if not nets or "integrator" not in _controllers(ds) or coord not in ds.dims:
        return _not_run(number, *texts, f"{name} lacks the integrator, a network or the {coord} sweep")
    order = sorted(ds[coord].values.tolist(), reverse=not ascending)
    ref = order[0]
    values: dict = {"coord": coord, "ref": ref, "n_sims": int(ds.sizes["sim"]), "per_magnitude": {}}
    decided = None
    texts_out = []
    for mag in ds.magnitude.values.tolist():
        stress, skipped = _stress_point(ds, coord, mag, order)
        if stress is None:
            values["per_magnitude"][f"{mag:g}"] = {"stress": None, "lost_lock": skipped}
            texts_out.append(f"m{mag:g}: integrator lost lock beyond {label}{ref:g}")
            continue
        res = _sweep(ds, coord, ref, stress, mag, nets)
        guard = {c: _prediction_guard(ds, c, magnitude=mag, **{coord: stress}) for c in nets}
        # the conditions significant after Holm over the family of (network, condition); the gap
        # only grows by prediction where the network also beats the high-gain baselines
        holm = holm_positive({(c, k): res[c][k] for c in nets for k in ("gain_change", "drop_advantage")})
        met = {c: {"gap_grows": holm[(c, "gain_change")] and guard[c][0] is not False,
                   "keeps": holm[(c, "drop_advantage")]} for c in nets}
        values["per_magnitude"][f"{mag:g}"] = {
            "stress": stress, "lost_lock": skipped,
            "integrator_strehl_ref": res["integrator"]["strehl_ref"],
            "integrator_strehl_stress": res["integrator"]["strehl_stress"],
            **{c: {"gain_ref": res[c]["gain_ref"].as_dict(), "gain_stress": res[c]["gain_stress"].as_dict(),
                   "gain_change": res[c]["gain_change"].as_dict(),
                   "drop_advantage": res[c]["drop_advantage"].as_dict(),
                   "strehl_ref": res[c]["strehl_ref"], "strehl_stress": res[c]["strehl_stress"],
                   "beats_high_gain_baselines": guard[c][0],
                   **{k: bool(v) for k, v in met[c].items()}} for c in nets}}
        texts_out.append(f"m{mag:g} {label}{ref:g}→{label}{stress:g}: " + ", ".join(
            f"{c} {res[c]['gain_ref'].text()} → {res[c]['gain_stress'].text()}" for c in nets))
        if np.isclose(mag, BRIGHT_MAGNITUDE):
            decided = (stress, skipped, res, met, guard, holm)
    if decided is None:
        return Verdict(number, *texts, "; ".join(texts_out) or "—", "not run",
                       f"no magnitude-8 point with the integrator in lock beyond {label}{ref:g} in {name}", values)
    stress, skipped, res, met, guard, holm = decided
    n_true = sum(v for c in nets for v in met[c].values())
    verdict = _verdict_of(n_true, 2 * len(paper_networks())) if len(nets) == len(paper_networks()) else (
        "partly" if n_true else "does not hold")
    sig = "significantly (Holm over the four) " if int(ds.sizes["sim"]) > 1 else ""
    detail = ", ".join(f"{c}: gain change {res[c]['gain_change'].text()} "
                       f"({'' if holm[(c, 'gain_change')] else 'not '}{sig}> 0), integrator's Strehl drop − {c}'s "
                       f"{res[c]['drop_advantage'].text(100, ' pp')} ({'' if met[c]['keeps'] else 'not '}{sig}> 0)"
                       for c in nets)
    skip = f" ({', '.join(f'{label}{v:g}' for v in skipped)} left out: integrator lost lock)" if skipped else ""
    high_gain = [f"{c} ({guard[c][1]})" for c in nets
                 if guard[c][0] is False and holm[(c, "gain_change")]]
    high_gain_txt = (f"; a growing gap that does not beat the high-gain baselines at {label}{stress:g} is what a "
                     f"higher loop gain buys, not prediction, and is not counted: {', '.join(high_gain)}"
                     if high_gain else "")
    unguarded = "" if any(g[0] is not None for g in guard.values()) else \
        " (no optimised-gain integrator or persistence in the results: the high-gain guard is not applied)"
    reason = (f"At mag 8 from {label}{ref:g} to {label}{stress:g}{skip}, {n_true} of {2 * len(paper_networks())} "
              f"conditions met — {detail}{high_gain_txt}{unguarded}{_ci_note(int(ds.sizes['sim']))}.")
    return Verdict(number, *texts, "; ".join(texts_out), verdict, reason, values)


C4 = ("with faster wind the networks keep their performance and the gap grows",
      "networks better at all wind speeds (base winds × 1, 2.5, 5, 10), the gap increasing with wind (Fig. 8)")


def claim_04_wind(preset: str) -> Verdict:
    """Claim 4, *the networks*: both dense and lstm.

    ``13_wind_speed`` at magnitude 8 (16 reported): reference ×1 (the smallest multiplier),
    stress point the largest multiplier at which the integrator keeps lock. Per network two
    conditions: (a) the paired gain over the integrator at the stress point exceeds that at ×1
    significantly (per-simulation difference of gains; the same seeds at every multiplier),
    and at the stress point the network is significantly above the optimised-gain integrator
    and persistence where the results hold them (the high-gain guard);
    (b) the network's Strehl drops significantly less than the integrator's from ×1 to the
    stress point (per simulation, integrator drop − network drop > 0).
    holds: (a) and (b) for both networks; partly: any of the four; does not hold: none.
    """
    return _sweep_claim(4, C4, preset, "13_wind_speed", "wind_multiplier", True, "×")


C5 = ("with worse seeing (smaller r0) the gap grows",
      "some gain at near-ideal seeing, the gap increasing as r0 decreases (Fig. 9)")


def claim_05_r0(preset: str) -> Verdict:
    """Claim 5, *the networks*: both dense and lstm.

    ``14_r0`` at magnitude 8 (16 reported), as claim 4 with r0: reference the largest r0,
    stress point the smallest r0 at which the integrator keeps lock. (a) gain at the stress
    point significantly larger than at the reference; (b) the network's Strehl drops
    significantly less than the integrator's. holds: (a) and (b) for both; partly: any of the
    four; does not hold: none. (The paper speaks of r0 "within the training range"; the sweep's
    extremes are used, with per-point gains in ``values``.)
    """
    return _sweep_claim(5, C5, preset, "14_r0", "r0_m", False, "r0=")


def _beats(number: int, texts: tuple[str, str], preset: str, name: str, what: str) -> Verdict:
    ds = _load(preset, name)
    if ds is None:
        return _not_run(number, *texts, _missing(preset, name))
    nets = _nets(ds)
    if not nets or "integrator" not in _controllers(ds):
        return _not_run(number, *texts, f"{name} lacks the integrator or a network")
    res = {}
    for m in ds.magnitude.values.tolist():
        s_int = _strehl(ds, "integrator", magnitude=m)
        for c in nets:
            res[(m, c)] = paired_gain(_strehl(ds, c, magnitude=m), s_int)
    sig = holm_positive(res)  # over the (magnitude, network) conditions
    n_true = sum(sig.values())
    verdict = _verdict_of(n_true, len(ds.magnitude) * len(paper_networks())) if len(nets) == len(paper_networks()) else (
        "partly" if n_true else "does not hold")
    losers = [f"{c} at mag {m:g}" for (m, c) in res if not sig[(m, c)]]
    n = int(ds.sizes["sim"])
    reason = (f"{what}: {n_true} of {len(res)} (network, magnitude) gains over the integrator are "
              f"{'significantly (Holm-corrected) ' if n > 1 else ''}positive"
              f"{' (not: ' + ', '.join(losers) + ')' if losers else ''}{_ci_note(n)}.")
    ours = "; ".join(f"m{m:g} {c} {st.text()}" for (m, c), st in res.items())
    values = {"n_sims": n, "gain_vs_integrator": {f"{m:g}": {c: res[(m, c)].as_dict() for c in nets}
                                                  for m in ds.magnitude.values.tolist()}}
    return Verdict(number, *texts, ours, verdict, reason, values)


C6 = ("wind changing every 50 frames: the networks still beat the integrator",
      "with the wind redrawn every 50 iterations the networks still reliably outperform the integrator (Fig. 10, single runs)")


def claim_06_changing_wind(preset: str) -> Verdict:
    """Claim 6, *the networks*: both dense and lstm, at every magnitude of ``15_changing_wind``
    (8 and 16). holds: all four paired gains over the integrator significantly > 0 (single runs:
    > 0); partly: some; does not hold: none."""
    return _beats(6, C6, preset, "15_changing_wind", "Under wind changing every 50 frames")


C7 = ("six layers instead of three: the dense network generalises, the LSTM suffers moderately",
      "on a 6-layer atmosphere the dense network generalises well, the LSTM somewhat suffers, the integrator is unaffected (Fig. 10)")


def claim_07_more_layers(preset: str) -> Verdict:
    """Claim 7, dense and lstm each with its own part of the claim.

    Gains over the integrator with 6 layers (``16_more_layers``) vs 3 layers
    (``12_single_runs``), per magnitude present in both (single runs: point estimates). Margin
    ``LAYERS_MARGIN`` = 1 percentage point of gain, about twice the per-simulation sd of the
    paired gain at the bright end of the quick preset's 11 (0.4–0.5 pp): smaller differences are
    within what one run scatters.

    * dense generalises: at every magnitude its 6-layer gain ≥ its 3-layer gain − 1 pp;
    * LSTM suffers moderately: at some magnitude its 6-layer gain is below its 3-layer gain by
      more than 1 pp, and at every magnitude its 6-layer gain ≥ −1 pp (not clearly below the
      integrator).

    holds: both; partly: one; does not hold: neither. The integrator's own Strehl change
    (3 → 6 layers) is reported in ``values``.
    """
    d6, d3 = _load(preset, "16_more_layers"), _load(preset, "12_single_runs")
    if d6 is None or d3 is None:
        miss = [_missing(preset, n) for n, d in (("16_more_layers", d6), ("12_single_runs", d3)) if d is None]
        return _not_run(7, *C7, "; ".join(miss))
    if any(c not in _controllers(d) for d in (d6, d3) for c in ("integrator", *paper_networks())):
        return _not_run(7, *C7, "16_more_layers or 12_single_runs lacks the integrator, dense or lstm")
    mags = [m for m in d6.magnitude.values.tolist() if _has(d3, "magnitude", m)]
    if not mags:
        return _not_run(7, *C7, "16_more_layers and 12_single_runs share no magnitude")
    g = {}
    for m in mags:
        for lay, d in ((6, d6), (3, d3)):
            s_int = _strehl(d, "integrator", magnitude=m)
            for c in paper_networks():
                g[(c, lay, m)] = paired_gain(_strehl(d, c, magnitude=m), s_int)
    M = LAYERS_MARGIN
    dense_ok = all(g[("dense", 6, m)].mean >= g[("dense", 3, m)].mean - M for m in mags)
    lstm_loses = any(g[("lstm", 6, m)].mean < g[("lstm", 3, m)].mean - M for m in mags)
    lstm_floor = all(g[("lstm", 6, m)].mean >= -M for m in mags)
    lstm_ok = lstm_loses and lstm_floor
    verdict = {2: "holds", 1: "partly", 0: "does not hold"}[int(dense_ok) + int(lstm_ok)]
    n = min(st.n for st in g.values())
    lstm_txt = ("loses > 1 pp somewhere but stays ≥ −1 pp" if lstm_ok else
                "never loses more than 1 pp" if not lstm_loses else "falls below −1 pp")
    reason = (f"Dense {'keeps' if dense_ok else 'does not keep'} its 3-layer gain within 1 pp at every magnitude; "
              f"the LSTM {lstm_txt} (6 vs 3 layers, {f'{n} simulations' if n > 1 else 'single runs'}: "
              f"point estimates with a 1 pp margin).")
    ours = "; ".join(f"m{m:g} " + ", ".join(f"{c} {g[(c, 3, m)].text()} → {g[(c, 6, m)].text()}" for c in paper_networks())
                     for m in mags)
    values = {"margin": M, "n_sims": n, "dense_generalises": dense_ok, "lstm_loses": lstm_loses,
              "lstm_at_least_integrator": lstm_floor,
              "gain": {f"{m:g}": {c: {"3_layers": g[(c, 3, m)].as_dict(), "6_layers": g[(c, 6, m)].as_dict()}
                                  for c in paper_networks()} for m in mags},
              "integrator_strehl": {f"{m:g}": {"3_layers": float(_strehl(d3, "integrator", magnitude=m).mean()),
                                               "6_layers": float(_strehl(d6, "integrator", magnitude=m).mean())}
                                    for m in mags}}
    return Verdict(7, *C7, ours, verdict, reason, values)


C8 = ("outer scale: almost no change",
      "L0 varied around the training value of 30 m: almost no change in performance for all three methods (Fig. 11)")


def claim_08_outer_scale(preset: str) -> Verdict:
    """Claim 8, *the networks*: both dense and lstm, at every magnitude of ``17_outer_scale``.

    Per network and magnitude: the per-L0 mean paired gains over the integrator; spread =
    max − min. ok: spread < ``L0_TOLERANCE`` = 2 pp; soft: larger, but the per-simulation
    difference of the gains at the two extreme L0 values is not significant (CI includes 0;
    not available with one simulation). holds: ok everywhere; partly: ok or soft everywhere;
    does not hold: somewhere neither. The integrator's own Strehl spread is in ``values``.
    """
    name = "17_outer_scale"
    ds = _load(preset, name)
    if ds is None:
        return _not_run(8, *C8, _missing(preset, name))
    nets = _nets(ds)
    if not nets or "integrator" not in _controllers(ds) or "L0_m" not in ds.dims:
        return _not_run(8, *C8, f"{name} lacks the integrator, a network or the L0 sweep")
    L0s = ds.L0_m.values.tolist()
    per, oks, softs, texts = {}, 0, 0, []
    n = int(ds.sizes["sim"])
    for m in ds.magnitude.values.tolist():
        s_int = {L: _strehl(ds, "integrator", magnitude=m, L0_m=L) for L in L0s}
        for c in nets:
            g = {L: relative_gain(_strehl(ds, c, magnitude=m, L0_m=L), s_int[L]) for L in L0s}
            means = {L: float(v.mean()) for L, v in g.items()}
            hi, lo = max(means, key=means.get), min(means, key=means.get)
            spread = means[hi] - means[lo]
            diff = paired_difference(g[hi], g[lo])
            ok = spread < L0_TOLERANCE
            soft = not ok and diff.has_ci and not diff.positive
            oks += ok
            softs += soft
            per[f"{m:g}/{c}"] = {"mean_gain_per_L0": {f"{L:g}": v for L, v in means.items()}, "spread": spread,
                                 "extreme_difference": diff.as_dict(), "ok": bool(ok), "soft": bool(soft)}
            texts.append(f"m{m:g} {c} spread {100 * spread:.1f} pp")
    total = len(per)
    complete = len(nets) == len(paper_networks())
    verdict = ("holds" if oks == total and complete else
               "partly" if oks + softs == total else "does not hold")
    strehl_spread = {f"{m:g}": float(np.ptp([_strehl(ds, "integrator", magnitude=m, L0_m=L).mean() for L in L0s]))
                     for m in ds.magnitude.values.tolist()}
    reason = (f"The gain over the integrator varies across L0 = {', '.join(f'{L:g}' for L in L0s)} m by less "
              f"than 2 pp in {oks} of {total} (magnitude, network) cases"
              f"{f', by more but not significantly in {softs}' if softs else ''}"
              f" (integrator Strehl spread {', '.join(f'm{k} {100 * v:.1f} pp' for k, v in strehl_spread.items())})"
              f"{_ci_note(n)}.")
    values = {"tolerance": L0_TOLERANCE, "n_sims": n, "L0_m": L0s, "per_case": per,
              "integrator_strehl_spread": strehl_spread}
    return Verdict(8, *C8, "; ".join(texts), verdict, reason, values)


C9 = ("PSD ratio maps: improvement along the wind at mag 8, across the whole control radius at mag 16",
      "residual PSD ratios: gains along the wind direction at mag 8; across the entire control radius at mag 16 (Figs. 12–13)")


def control_radius_m(ds: xr.Dataset) -> float:
    """The DM control radius 1/(2d) in cycles/m (d: subaperture size from ``config_json``);
    the PSD grid's largest |fx| when the file carries no configuration."""
    try:
        cfg = json.loads(ds.attrs["config_json"])
        d = cfg["telescope"]["diameter_m"] / cfg["wfs"]["n_subapertures"]
        return 1.0 / (2.0 * d)
    except (KeyError, ValueError, TypeError):
        return float(np.abs(ds.fx.values).max())


def psd_regions(fx, fy, fc: float, direction_deg: float, half_width_deg: float = PSD_WEDGE_DEG):
    """Boolean masks [fy, fx] of the pixels with 0 < |f| ≤ fc: all of them, the wedge along
    the wind (both signs: the PSD of a real field is symmetric) and the wedge across it.

    Directions as the simulator's (counter-clockwise from +x, x the last array axis, see
    ``sim.atmosphere``); the PSD's (fy, fx) axes are the phase array's (rows, columns). The
    origin (piston) has no direction and is left out.
    """
    FX, FY = np.meshgrid(np.asarray(fx, float), np.asarray(fy, float))
    r = np.hypot(FX, FY)
    inside = (r > 0) & (r <= fc * (1 + 1e-6))
    th = np.degrees(np.arctan2(FY, FX))

    def wedge(phi):
        d = (th - phi + 90.0) % 180.0 - 90.0  # angle to the line through the origin at phi
        return inside & (np.abs(d) <= half_width_deg)

    return inside, wedge(direction_deg), wedge(direction_deg + 90.0)


def claim_09_psd(preset: str) -> Verdict:
    """Claim 9, *the networks*: both dense and lstm, both wind directions of ``18_psd``.

    ratio = psd_net / psd_integrator; pixels 0 < |f| ≤ 1/(2d) (the control radius).
    mag 8 condition: the mean log10 ratio in the ±20° wedge along the wind direction is < 0
    and below that in the perpendicular wedge. mag 16 condition: ratio < 1 on ≥ 80 % of the
    pixels. holds: every (network, direction, magnitude) condition met; partly: some; does not
    hold: none. One long run per point: no CI.
    """
    name = "18_psd"
    ds = _load(preset, name)
    if ds is None:
        return _not_run(9, *C9, _missing(preset, name))
    nets = _nets(ds)
    if "psd" not in ds or not nets or "integrator" not in _controllers(ds):
        return _not_run(9, *C9, f"{name} lacks psd, the integrator or a network")
    fc = control_radius_m(ds)
    p = ds["psd"]
    if "sim" in p.dims:
        p = p.isel(sim=0)
    res, texts, n_true, n_all = {}, [], 0, 0
    for m in (BRIGHT_MAGNITUDE, FAINT_MAGNITUDE):
        if not _has(ds, "magnitude", m):
            continue
        for d in ds.direction_deg.values.tolist():
            inside, along, across = psd_regions(ds.fx.values, ds.fy.values, fc, d)
            ref = p.sel(magnitude=m, direction_deg=d, controller="integrator").transpose("fy", "fx").values
            for c in nets:
                lr = np.log10(p.sel(magnitude=m, direction_deg=d, controller=c).transpose("fy", "fx").values / ref)
                a, x, frac = float(lr[along].mean()), float(lr[across].mean()), float((lr[inside] < 0).mean())
                ok = (a < 0 and a < x) if m == BRIGHT_MAGNITUDE else frac >= PSD_FAINT_FRACTION
                n_true += ok
                n_all += 1
                res[f"{m:g}/{d:g}/{c}"] = {"log10_ratio_along": a, "log10_ratio_across": x,
                                           "fraction_improved": frac, "ok": bool(ok)}
                texts.append(f"m{m:g} {d:g}° {c}: " + (f"along {a:+.3f} / across {x:+.3f}" if m == BRIGHT_MAGNITUDE
                                                       else f"{100 * frac:.0f} % improved"))
    if not n_all:
        return _not_run(9, *C9, f"{name} has neither magnitude 8 nor 16")
    full = len(nets) == len(paper_networks())
    verdict = _verdict_of(n_true, n_all) if full else ("partly" if n_true else "does not hold")
    frames_txt = f" ({ds.sizes['frame']} frames)" if "frame" in ds.dims else ""
    reason = (f"{n_true} of {n_all} (magnitude, direction, network) conditions met (mag 8: mean log10 PSD ratio "
              f"along the wind < 0 and < across; mag 16: ratio < 1 on ≥ {100 * PSD_FAINT_FRACTION:.0f} % of the "
              f"control radius {fc:g} m⁻¹); one run per point{frames_txt}, no CI.")
    values = {"control_radius_per_m": fc, "wedge_half_width_deg": PSD_WEDGE_DEG,
              "fraction_threshold": PSD_FAINT_FRACTION, "frames": int(ds.sizes.get("frame", 0)), "cases": res}
    return Verdict(9, *C9, "; ".join(texts), verdict, reason, values)


C10 = ("the LSTM suits servo-lag-dominated cases, the dense network noise-dominated ones",
       "LSTM better where servo lag dominates (bright star, fast wind), dense better for faint stars (conclusions)")


def claim_10_lstm_vs_dense(preset: str) -> Verdict:
    """Claim 10, the LSTM against the dense network: per simulation S_lstm / S_dense − 1.

    Servo-lag point: magnitude 8 at the largest wind multiplier of ``13_wind_speed`` (should be
    > 0, and the LSTM there significantly above the optimised-gain integrator and persistence
    where the results hold them: the high-gain guard). Noise point: magnitude 16 of ``11_strehl_vs_magnitude`` (more simulations; ``13`` at
    (16, ×1) if 11 is missing; should be < 0). holds: both significant in the expected sign;
    partly: one; does not hold: none.
    """
    d13, d11 = _load(preset, "13_wind_speed"), _load(preset, "11_strehl_vs_magnitude")
    both = ("dense", "lstm")
    lag = noise = None
    values: dict = {}
    if d13 is not None and all(c in _controllers(d13) for c in both) and _has(d13, "magnitude", BRIGHT_MAGNITUDE):
        wm = float(d13.wind_multiplier.max())
        at = {"magnitude": BRIGHT_MAGNITUDE, "wind_multiplier": wm}
        lag = paired_gain(_strehl(d13, "lstm", **at), _strehl(d13, "dense", **at))
        values["servo_lag_point"] = {"file": "13_wind_speed", **at, **lag.as_dict()}
        if "integrator" in _controllers(d13):  # context: are the networks any good there at all?
            values["servo_lag_point"]["gain_vs_integrator"] = {
                c: paired_gain(_strehl(d13, c, **at), _strehl(d13, "integrator", **at)).as_dict() for c in both}
    if d11 is not None and all(c in _controllers(d11) for c in both) and _has(d11, "magnitude", FAINT_MAGNITUDE):
        at = {"magnitude": FAINT_MAGNITUDE}
        noise = paired_gain(_strehl(d11, "lstm", **at), _strehl(d11, "dense", **at))
        values["noise_point"] = {"file": "11_strehl_vs_magnitude", **at, **noise.as_dict()}
    elif (d13 is not None and all(c in _controllers(d13) for c in both) and _has(d13, "magnitude", FAINT_MAGNITUDE)):
        at = {"magnitude": FAINT_MAGNITUDE, "wind_multiplier": float(d13.wind_multiplier.min())}
        noise = paired_gain(_strehl(d13, "lstm", **at), _strehl(d13, "dense", **at))
        values["noise_point"] = {"file": "13_wind_speed", **at, **noise.as_dict()}
    if lag is None or noise is None:
        miss = [_missing(preset, n) for n, d in (("13_wind_speed", d13), ("11_strehl_vs_magnitude", d11)) if d is None]
        return _not_run(10, *C10, _join(miss) or "dense and lstm not both at the servo-lag and noise points")
    sp = values["servo_lag_point"]
    # the LSTM suits servo lag only if it predicts there: beats the high-gain baselines, not
    # only the dense network
    lag_guard, lag_guard_txt = _prediction_guard(d13, "lstm", magnitude=BRIGHT_MAGNITUDE,
                                                 wind_multiplier=sp["wind_multiplier"])
    sp["lstm_beats_high_gain_baselines"] = lag_guard
    n_true = int(lag.positive and lag_guard is not False) + int(noise.negative)
    verdict = {2: "holds", 1: "partly", 0: "does not hold"}[n_true]
    ctx = sp.get("gain_vs_integrator", {})
    ctx_txt = (" (there " + ", ".join(f"{c} {100 * ctx[c]['mean']:+.1f} %" for c in both) + " against the integrator)"
               if ctx else "")
    guard_txt = ("" if lag_guard is None else
                 f"; there the LSTM {'beats' if lag_guard else 'does not beat'} the high-gain baselines "
                 f"({lag_guard_txt}){'' if lag_guard or not lag.positive else ': a high-gain effect, not counted'}")
    reason = (f"LSTM over dense is {lag.text()} at mag 8, wind ×{sp['wind_multiplier']:g}{ctx_txt} "
              f"({'significantly > 0' if lag.positive else 'not significantly > 0'}){guard_txt}, and {noise.text()} "
              f"at mag 16 ({'significantly < 0' if noise.negative else 'not significantly < 0'})"
              f"{_ci_note(min(lag.n, noise.n))}.")
    ours = f"lstm/dense−1: m8 ×{sp['wind_multiplier']:g} {lag.text()}; m16 {noise.text()}"
    return Verdict(10, *C10, ours, verdict, reason, values)


C11 = ("the dense model runs at 200 Hz", "dense model runs at 200 Hz without any GPU optimisation (discussion)")


def infer_json_path() -> Path:
    return paths.root().joinpath(*INFER_JSON)


def claim_11_speed(preset: str) -> Verdict:
    """Claim 11, the dense model at the paper's width (3 blocks × 5 layers × 32 filters).

    ``results/bench/infer.json`` (shared by all presets; ``preset`` is not used): entries
    ``cpu.dense.paper.<runtime>-<precision>-<threads>t`` at batch 1; rate = 1000 / p99_ms
    (the rate a real-time loop can count on). holds: both the fastest configuration and plain
    eager fp32 on one thread reach 200 Hz; partly: only the fastest (an optimised runtime);
    does not hold: none. The p50 rates and the CPU are reported.
    """
    p = infer_json_path()
    if not p.exists():
        return _not_run(11, *C11, f"{p} not found")
    doc = json.loads(p.read_text())
    entries = {k: v for k, v in doc.get("cpu", {}).get("dense", {}).get("paper", {}).items()
               if isinstance(v, dict) and k.endswith("t") and "-" in k and "p99_ms" in v}
    if not entries:
        return _not_run(11, *C11, f"{p} has no cpu.dense.paper entries")
    fastest = min(entries, key=lambda k: entries[k]["p99_ms"])
    eager = entries.get("eager-fp32-1t")
    cpu = doc.get("_meta", {}).get("cpu_model", "unknown CPU")
    r_fast = 1000.0 / entries[fastest]["p99_ms"]
    r_eager = 1000.0 / eager["p99_ms"] if eager else math.nan
    verdict = ("holds" if r_fast >= RATE_HZ and r_eager >= RATE_HZ else
               "partly" if r_fast >= RATE_HZ else "does not hold")
    e_txt = (f"eager fp32 1 thread {r_eager:.0f} Hz at p99 ({1000.0 / eager['p50_ms']:.0f} Hz at p50)"
             if eager else "no eager fp32 1-thread entry")
    reason = (f"Paper-width dense model at batch 1 on {cpu}: fastest {fastest} {r_fast:.0f} Hz at p99, {e_txt}; "
              f"{'both reach' if verdict == 'holds' else 'only the optimised runtime reaches' if verdict == 'partly' else 'none reaches'} "
              f"{RATE_HZ:.0f} Hz.")
    ours = f"{fastest} {r_fast:.0f} Hz; eager-fp32-1t {r_eager:.0f} Hz (p99, {cpu})"
    values = {"file": str(paths.in_project(Path(p))), "width": "paper", "cpu_model": cpu, "fastest": fastest,
              "fastest_rate_p99_hz": r_fast, "fastest_rate_p50_hz": 1000.0 / entries[fastest]["p50_ms"],
              "eager_fp32_1t_rate_p99_hz": r_eager,
              "eager_fp32_1t_rate_p50_hz": 1000.0 / eager["p50_ms"] if eager else math.nan,
              "gflop_per_call": doc.get("_meta", {}).get("gflop_per_call", {}).get("paper", {}).get("dense")}
    return Verdict(11, *C11, ours, verdict, reason, values)


CLAIMS: tuple[Callable[[str], Verdict], ...] = (
    claim_01_faint_gain, claim_02_every_magnitude, claim_03_prior, claim_04_wind, claim_05_r0,
    claim_06_changing_wind, claim_07_more_layers, claim_08_outer_scale, claim_09_psd,
    claim_10_lstm_vs_dense, claim_11_speed)


# --------------------------------------------------------------------------------------------
# all claims

def verdicts(preset: str) -> list[Verdict]:
    """The eleven verdicts for ``preset``, in claim order."""
    out = []
    for f in CLAIMS:
        v = f(preset)
        log.info("claim %d (%s): %s", v.number, preset, v.verdict)
        out.append(v)
    return out


RESULT_FILES = ("10_prior_effect", "11_strehl_vs_magnitude", "12_single_runs", "13_wind_speed", "14_r0",
                "15_changing_wind", "16_more_layers", "17_outer_scale", "18_psd")


def presets_with_results(first: str) -> list[str]:
    """``first``, then every other preset (smoke excepted) whose results directory holds one of
    the figure files and is not the directory of a preset already listed (``quick`` and
    ``paper`` share the top-level ``results/``)."""
    out, dirs = [first], [_results_dir(first)]
    for p in paths.PRESETS:
        d = _results_dir(p)
        if p in out or p == "smoke" or d is None or d in dirs:
            continue
        if any((d / f"{n}.nc").exists() for n in RESULT_FILES):
            out.append(p)
            dirs.append(d)
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def claims_table(presets=("quick", "medium")) -> str:
    """Markdown table: one row per claim; for each preset its numbers and verdict with the
    reason ("not run" where the preset has no results)."""
    presets = tuple(presets)
    if not presets:
        raise ValueError("claims_table needs at least one preset")
    cols = {p: verdicts(p) for p in presets}
    seen: dict = {}
    for p in presets:
        d = _results_dir(p)
        if d is not None and d in seen.values():
            log.warning("presets %s and %s read the same results directory %s", p,
                        next(k for k, v in seen.items() if v == d), d)
        seen[p] = d
    head = ["#", "claim", "paper"] + [h for p in presets
                                      for h in (f"ours ({p})", f"ceiling ({p})", f"verdict ({p})")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in range(len(CLAIMS)):
        first = cols[presets[0]][i]
        row = [str(first.number), first.claim, first.paper]
        for p in presets:
            v = cols[p][i]
            row += [v.ours, v.ceiling or "—", f"**{v.verdict}** — {v.reason}"]
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def verdict_table(presets=("medium", "quick")) -> str:
    """Markdown table, one short row per claim: the claim and each preset's verdict (the
    README's; the paper's numbers, ours and the reasons are :func:`claims_table`'s)."""
    presets = tuple(presets)
    if not presets:
        raise ValueError("verdict_table needs at least one preset")
    cols = {p: verdicts(p) for p in presets}
    head = ["#", "claim"] + list(presets)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in range(len(CLAIMS)):
        first = cols[presets[0]][i]
        row = [str(first.number), first.claim] + [cols[p][i].verdict for p in presets]
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)  # strict JSON has no NaN
    return x


def claims_dataset(preset: str) -> dict:
    """The verdicts as a JSON-able dict (NaN → null), for ``results_dir(preset)/claims.json``."""
    vs = verdicts(preset)
    d = _results_dir(preset)
    return _jsonable({"preset": preset, "results_dir": str(paths.in_project(d)) if d is not None else None,
                      "confidence": CONFIDENCE, "lock_strehl": LOCK_STREHL,
                      "counts": {k: sum(v.verdict == k for v in vs) for k in VERDICTS},
                      "claims": [asdict(v) for v in vs]})


def save_claims(preset: str, path: str | Path | None = None) -> Path:
    """Write :func:`claims_dataset` as JSON (default ``results_dir(preset)/claims.json``)."""
    out = Path(path) if path is not None else paths.results_dir(preset) / "claims.json"
    out.write_text(json.dumps(claims_dataset(preset), indent=1, ensure_ascii=False, allow_nan=False) + "\n")
    return out
