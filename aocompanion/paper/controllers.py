"""The controller registry: every controller the figures compare, declared once.

An entry gives a controller's name (the ``controller`` coordinate of every results file), its
family, its label and colour in the plots, the artefact it needs from a preset's models
directory and how it is built from that artefact. The figures (``experiments``), the plots,
the claims, the summary and the headline points all read this table, so a new controller is one
:func:`register` call.

Families:

- ``classical``: the POL integrator (the paper's gain, the loop every gain is quoted against),
  the integrator with its gain optimised per magnitude, persistence (the integrator at gain 1:
  what a predictor that only copies its newest frame achieves) and ``integrator_paper``, the
  paper's classical loop (gain 0.35 through the plain pseudo-inverse of D, every actuator free,
  waffle kept: ``control.plain_reconstructor``);
- ``linear``: the linear predictors (the claims' and the summary's "best linear predictor" is
  the best of these at each point);
- ``network``: trained networks (a training directory under the models directory, named as the
  entry); ``paper=True`` marks the paper's two, the dense CNN and the ConvLSTM, which the
  claims judge. A name without an objective is trained on the paper's L1 slope loss;
  ``_mse`` marks the modal mirror-error objective. A network trained again with another
  training seed is ``<name>_seed<k>`` (:data:`SEED_NAME`, :func:`seed_replicas`): not an entry
  of its own, it takes its entry's style with the seed in the label;
- ``reference``: zero-latency or noise-free references (oracle, DM best fit): bounds, not
  competitors.

``from_start``: the controller runs from frame 0 instead of taking over from the POL integrator
at the switch (the integrator itself and the references).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from aocompanion.control.adaptive_linear import AdaptiveLinearController, adapt_from_photons
from aocompanion.control.gain_scan import OptimisedIntegrator, best_gains
from aocompanion.control.integrator import Persistence, POLIntegrator
from aocompanion.control.linear import LinearPredictiveController, LinearPredictor
from aocompanion.control.noise_aware_linear import DEFAULT_EDGES, NoiseAwareController, NoiseAwareLinearPredictor
from aocompanion.control.plain_reconstructor import PlainReconstructor
from aocompanion.control.reference import DMBestFit, Oracle
from aocompanion.control.spatiotemporal_linear import SpatioTemporalController, SpatioTemporalPredictor
from aocompanion.control.watchdog import guarded
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams

# The adaptive linear predictor's settings in every figure. Chosen between (0.998, 200) and
# (0.99, 50) at magnitude 8 on 8 simulations of seeds 10 000.. (winds x 1: +0.20 / +0.36 %,
# winds x 5: +12.0 / +20.2 % over the integrator); not tuned further.
ADAPTIVE_FORGETTING = 0.99
ADAPTIVE_PRIOR_FRAMES = 50.0


FAMILIES = ("classical", "linear", "network", "reference")


@dataclass(frozen=True)
class ControllerEntry:
    """One controller of the figures (module docstring).

    name : the results' controller name.
    family : one of :data:`FAMILIES`.
    label : legend text.
    color : matplotlib colour (None: the cycle's next).
    linestyle : matplotlib line style.
    artefact : what it needs, relative to a preset's models directory (``"linear/linear.pt"``;
        for a network its training directory, ``"<name>"``); None: nothing.
    needs : what the artefact is, for the message when it is missing ("gain scan").
    build : ``build(artefact_path, context) -> factory`` of per-batch controllers
        (``factory(params: SimParams) -> Controller``); ``context`` holds ``preset`` and
        ``gain``. None for networks (built from their checkpoint by ``experiments``).
    paper : one of the paper's two networks (claims).
    from_start : runs from frame 0 (no switch from the POL integrator).
    gain_reference : the networks' gains are quoted against it (headline points).
    plain_artefact : a linear predictor's artefact for the plain pseudo-inverse of D (its
        ``<name>@plain`` twin, :data:`PLAIN_SUFFIX`): a modal predictor predicts the modes of the
        command matrix it was fitted for, so its twin needs a fit in D+'s row space
        (``plain_fit``, the command that makes it); a predictor of slopes alone needs none
        (``artefact`` itself). None: no twin.
    plain_fit : the command that fits ``plain_artefact`` (for the message when it is missing).
    """

    name: str
    family: str
    label: str
    color: str | None = None
    linestyle: str = "-"
    artefact: str | None = None
    build: Callable | None = None
    paper: bool = False
    from_start: bool = False
    gain_reference: bool = False
    needs: str = ""
    plain_artefact: str | None = None
    plain_fit: str = ""

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"ControllerEntry.family must be one of {FAMILIES}, got {self.family!r}")
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"ControllerEntry.name must be a non-empty string, got {self.name!r}")


# --- builders of the baselines (artefact path, context) -> factory -------------------------
def _integrator(path, ctx):
    gain = ctx.get("gain", 0.35)
    return lambda p: POLIntegrator(gain)


def _integrator_paper(path, ctx):
    gain = ctx.get("gain", 0.35)
    return lambda p: PlainReconstructor(POLIntegrator(gain), name="integrator_paper")


def _persistence(path, ctx):
    return lambda p: Persistence()


def _optimised_integrator(path, ctx):
    import xarray as xr


    table = best_gains(xr.load_dataset(path, engine="h5netcdf"))
    return lambda p, t=table: OptimisedIntegrator(t, p.magnitude, p.r0_m)


def _linear(path, ctx):
    pred = LinearPredictor.load(path)
    return lambda p, q=pred: LinearPredictiveController(q, name="linear")


def _adaptive(path, ctx):
    pred = LinearPredictor.load(path)
    # refitted on the run's own telemetry, from the batch fit: memory 100 frames, the batch fit
    # weighted as 50 frames (ADAPTIVE_*)
    return lambda p, q=pred: guarded(AdaptiveLinearController(
        q, forgetting=ADAPTIVE_FORGETTING, prior_frames=ADAPTIVE_PRIOR_FRAMES, name="adaptive",
        adapt=adapt_from_photons(AOSystem.cached(system_preset()).photons_per_subaperture(p.magnitude))))


def _noise_aware(path, ctx):
    pred = NoiseAwareLinearPredictor.load(path)
    return lambda p, q=pred: guarded(NoiseAwareController(q, p.magnitude))


def _spatiotemporal(path, ctx):
    pred = SpatioTemporalPredictor.load(path)
    return lambda p, q=pred: guarded(SpatioTemporalController(q))


def _oracle(path, ctx):
    return lambda p: Oracle()


def _dm_best_fit(path, ctx):
    return lambda p: DMBestFit()


# --- the registry -------------------------------------------------------------------------
# the pooled modal predictor fitted in the plain pseudo-inverse's row space (linear@plain, adaptive@plain)
_PLAIN_POOLED = f"linear/{LinearPredictor.PLAIN_FILE}"
_FIT_PLAIN = "aoc fit-linear --reconstructor plain"

_ENTRIES = [
    ControllerEntry("integrator", "classical", "POL integrator (g=0.35)", "#444444", build=_integrator,
                    from_start=True, gain_reference=True),
    ControllerEntry("integrator_opt", "classical", "optimised-gain integrator", "#8c6d31",
                    artefact="gain_scan/gain_scan.nc", build=_optimised_integrator, gain_reference=True,
                    needs="gain scan (optimised integrator)"),
    ControllerEntry("integrator_paper", "classical", "paper's loop: POL integrator (g=0.35), plain D⁺", "#7f7f7f",
                    linestyle="--", build=_integrator_paper, from_start=True, gain_reference=True),
    ControllerEntry("persistence", "classical", "persistence ŝ(t+2)=s(t) (integrator g=1)", "#c49c94",
                    linestyle=":", build=_persistence),
    ControllerEntry("linear", "linear", "linear MMSE predictor", "#17becf", linestyle="-.",
                    artefact="linear/linear.pt", build=_linear, gain_reference=True, needs="linear predictor",
                    plain_artefact=_PLAIN_POOLED, plain_fit=_FIT_PLAIN),
    ControllerEntry("adaptive", "linear", "adaptive linear (RLS)", "#e377c2", linestyle="-.",
                    artefact="linear/linear.pt",
                    build=_adaptive, needs="linear predictor (adaptive)",
                    plain_artefact=_PLAIN_POOLED, plain_fit=_FIT_PLAIN),
    ControllerEntry("linear_noise_aware", "linear", "noise-aware linear", "#bcbd22", linestyle="-.",
                    artefact="linear/noise_aware.pt", build=_noise_aware, needs="noise-aware linear predictor",
                    plain_artefact=f"linear/{NoiseAwareLinearPredictor.PLAIN_FILE}",
                    plain_fit=_FIT_PLAIN + " --noise-aware " + " ".join(f"{m:g}" for m in DEFAULT_EDGES)),
    # it predicts slopes, not the command matrix's modes: the same predictor serves D+
    ControllerEntry("linear_spatiotemporal", "linear", "spatio-temporal linear", "#9edae5", linestyle="-.",
                    artefact="linear/spatiotemporal.pt", build=_spatiotemporal,
                    needs="spatio-temporal linear predictor", plain_artefact="linear/spatiotemporal.pt"),
    ControllerEntry("dense", "network", "dense CNN", "#1f77b4", artefact="dense", paper=True),
    ControllerEntry("lstm", "network", "ConvLSTM", "#d62728", artefact="lstm", paper=True),
    ControllerEntry("dense_noprior", "network", "dense CNN, no prior", "#aec7e8", artefact="dense_noprior"),
    ControllerEntry("lstm_noprior", "network", "ConvLSTM, no prior", "#ff9896", artefact="lstm_noprior"),
    ControllerEntry("dense_linskip", "network", "dense CNN, linear skip", "#9467bd", artefact="dense_linskip"),
    ControllerEntry("lstm_linskip", "network", "ConvLSTM, linear skip", "#ff7f0e", artefact="lstm_linskip"),
    ControllerEntry("dense_closed_loop", "network", "dense CNN, closed-loop fine-tune", None,
                    artefact="dense_closed_loop"),
    ControllerEntry("dense_noprior_closed_loop", "network", "dense CNN, no prior, closed-loop fine-tune", None,
                    artefact="dense_noprior_closed_loop"),
    ControllerEntry("dense_noprior_mse", "network", "dense CNN, no prior, modal-MSE objective", "#08306b",
                    linestyle="--", artefact="dense_noprior_mse"),
    ControllerEntry("dense_mse", "network", "dense CNN, modal-MSE objective", "#6baed6", linestyle="--",
                    artefact="dense_mse"),
    ControllerEntry("dense_noprior_mse_closed_loop", "network",
                    "dense CNN, no prior, modal-MSE objective, closed-loop fine-tune", None,
                    artefact="dense_noprior_mse_closed_loop"),
    ControllerEntry("oracle", "reference", "oracle (noise-free M s*, no lag)", "#2ca02c", linestyle="--",
                    build=_oracle, from_start=True),
    ControllerEntry("lagged-oracle", "reference", "oracle with the loop's lag", None, linestyle="-.",
                    from_start=True),
    ControllerEntry("dm-best-fit", "reference", "DM best fit F⁺Φ (fitting limit)", "#98df8a", linestyle=":",
                    build=_dm_best_fit, from_start=True),
]
REGISTRY: dict[str, ControllerEntry] = {e.name: e for e in _ENTRIES}


def register(entry: ControllerEntry, *, replace: bool = False) -> ControllerEntry:
    """Add ``entry`` (after the others of its family, so the figures keep their order);
    ValueError if its name is taken, unless ``replace``. Returns it."""
    if entry.name in REGISTRY and not replace:
        raise ValueError(f"controller {entry.name!r} is already registered; pass replace=True to replace it")
    items = [e for e in REGISTRY.values() if e.name != entry.name]
    last = max((i for i, e in enumerate(items) if e.family == entry.family), default=len(items) - 1)
    items.insert(last + 1, entry)
    REGISTRY.clear()
    REGISTRY.update({e.name: e for e in items})
    return entry


def unregister(name: str) -> None:
    REGISTRY.pop(name, None)


def entry(name: str) -> ControllerEntry | None:
    return REGISTRY.get(name)


def names(family: str | None = None, **flags: bool) -> tuple[str, ...]:
    """Registered names of ``family`` (all with None), with the given flags (e.g. ``paper=True``),
    in registry order."""
    if family is not None and family not in FAMILIES:
        raise ValueError(f"family = {family!r} is not one of {FAMILIES}")
    return tuple(e.name for e in REGISTRY.values()
                 if (family is None or e.family == family) and all(getattr(e, k) == v for k, v in flags.items()))


# a network trained again with another training seed: "<name>_seed<k>" beside "<name>" (seed 0)
SEED_NAME = re.compile(r"^(?P<base>.+)_seed(?P<seed>[1-9][0-9]*)$")


def seed_replicas(names, models_dir: Path) -> tuple[str, ...]:
    """The ``<name>_seed<k>`` training directories under ``models_dir`` of the networks in
    ``names``, in the order of ``names`` then seed."""
    models_dir = Path(models_dir)
    found = [(m["base"], int(m["seed"]), d.name) for d in (models_dir.iterdir() if models_dir.is_dir() else ())
             if d.is_dir() and (m := SEED_NAME.match(d.name)) and m["base"] in names]
    order = {n: i for i, n in enumerate(names)}
    return tuple(n for _, _, n in sorted(found, key=lambda t: (order[t[0]], t[1])))


def seed_groups(networks) -> dict[str, list[str]]:
    """The networks trained more than once, with other training seeds: ``{name: [name,
    name_seed1, ...]}`` for each ``name`` present with at least one ``name_seed<k>`` (seed
    order); a replica without its seed-0 run forms no group."""
    nets = list(networks)
    groups: dict[str, list[tuple[int, str]]] = {}
    for n in nets:
        m = SEED_NAME.match(n)
        if m and m["base"] in nets:
            groups.setdefault(m["base"], [(0, m["base"])]).append((int(m["seed"]), n))
    return {base: [n for _, n in sorted(members)] for base, members in groups.items()}


# a controller driven through the plain pseudo-inverse of D (the paper's reconstructor) instead of
# the regularised command matrix: "<name>@plain" (``headline_points.with_plain_reconstructor``)
PLAIN_SUFFIX = "@plain"


def is_network(name: str) -> bool:
    """A trained network: registered as one, or any name the registry does not know (a
    network trained under a name of its own); a ``<name>@plain`` twin is what ``<name>`` is."""
    e = REGISTRY.get(name.removesuffix(PLAIN_SUFFIX))
    return e is None or e.family == "network"


def style(name: str) -> dict:
    """Matplotlib keywords (color, label, ls) of ``name``; a seed replica its network's, the
    seed in the label and a dotted line; other unregistered names get their name."""
    e = REGISTRY.get(name)
    m = SEED_NAME.match(name)
    if e is None and m and m["base"] in REGISTRY:
        base = style(m["base"])
        return {**base, "label": f"{base['label']} (training seed {m['seed']})", "ls": ":"}
    if e is None:
        return {"color": None, "label": name, "ls": "-"}
    return {"color": e.color, "label": e.label, "ls": e.linestyle}


def label(name: str) -> str:
    return style(name)["label"]


def baseline_factories(model_dir: Callable[[str], Path], missing: Callable[[str, Path], None], *,
                       gain: float = 0.35, preset: str | None = None,
                       families: tuple[str, ...] = ("classical", "linear")) -> dict[str, Callable[[SimParams], object]]:
    """Factories of the registered non-network controllers of ``families`` whose artefact is
    present (``model_dir(relative) -> Path``); ``missing(what, path)`` is called for the others."""
    ctx = {"gain": gain, "preset": preset}
    out = {}
    for e in REGISTRY.values():
        if e.family not in families or e.build is None:
            continue
        path = model_dir(e.artefact) if e.artefact else None
        if path is not None and not path.exists():
            missing(e.needs or f"{e.label} ({e.name})", path)
            continue
        out[e.name] = e.build(path, ctx)
    return out


__all__ = ["ControllerEntry", "FAMILIES", "PLAIN_SUFFIX", "REGISTRY", "SEED_NAME", "baseline_factories", "entry", "is_network",
           "label", "names", "register", "seed_groups", "seed_replicas", "style", "unregister"]
