"""Model cards: what a reader needs beside each shipped network before using it, generated
into ``weights/<preset>/MODEL_CARD.md`` from the manifest, the shipped checkpoint and the
preset's committed results, so a card cannot drift from the numbers it quotes.

Each network's card gives its architecture; the data it expects (POL slope maps, the
normalisation ``scale_arcsec``, history and lead); the campaign it was trained on; the recipe
(learning rate, batch, the prior's weight, objective, precision); how training ended (the
manifest's ``stopped_by``, epochs, samples seen and passes over the training split, the code
commit); its open-loop mirror error per magnitude bin on the held-out split against
persistence and the linear predictors (``02_training_open_loop``); its closed-loop paired
K-Strehl gains at the headline points against the registry's gain references (the integrators
and the linear predictor) and the best linear predictor, computed by
``headline_points.point_gains`` as the headline table is; and its intended use and limitations, the
data-driven ones computed (not converged; worse than persistence in a bin, paired as the
decision rule reads; losing to the integrator at a headline point).

Written by ``aoc models --cards`` and by ``aoc reproduce`` with the summaries; the
networks are read from the manifest, so a newly shipped network gets a card at the next run.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.models.weights import load_checkpoint
from aocompanion.paper import controllers as registry, experiments, headline_points
from aocompanion.train.closed_loop import CONVERGED_UPDATES, CONVERGED_VAL_SIMS, fine_tune_converged
from aocompanion.train.trainer import CONVERGED_PASSES
from aocompanion.zoo import shipped

log = logging.getLogger(__name__)

CARD = shipped.CARD
POINT_TEXT = {"mag16": "magnitude 16, Table-1 winds", "mag8_winds5": "magnitude 8, winds × 5"}
RECIPE = (("lr", "learning rate"), ("batch_size", "batch"), ("prior", "adversarial prior"), ("gamma", "prior weight γ"),
          ("loss", "objective"), ("select_on", "selected on"), ("precision", "precision"), ("seed", "seed"),
          ("max_steps_per_epoch", "steps per epoch (cap)"), ("patience", "patience (epochs)"))


CONVERGENCE_RULE = ("a plateau of the validation mirror error after a learning-rate decay, or a budget of "
                    f"at least {CONVERGED_PASSES:g} passes")
FINE_TUNE_RULE = (f"at least {CONVERGED_UPDATES:,} updates (a fine-tune has no plateau rule), ".replace(",", " ", 1)
                  + f"validated on at least {CONVERGED_VAL_SIMS} held-out closed loops")


def _yes(v) -> str:
    return ("yes" if v else "no") if isinstance(v, bool) else str(v)


def _recipe(e: dict, tc: dict) -> str:
    """The recipe's settings, as trained (the entry's precision, not the configured "auto");
    a closed-loop fine-tune's own settings."""
    if e.get("fine_tune"):
        c = e["fine_tune"].get("config") or {}
        return "closed loop through the differentiable simulator; " + "; ".join(
            f"{k.replace('_', ' ')} {_yes(v)}" for k, v in sorted(c.items()))
    parts = [f"{label} {_yes(tc[k])}" for k, label in RECIPE if k in tc and k != "precision"]
    if "loss" not in tc:
        parts.append("objective l1 on slopes (the paper's)")
    return "; ".join(parts + [f"precision {e.get('precision', tc.get('precision', '?'))}"])


def _epochs(e: dict) -> str:
    done, kept = e.get("epochs_trained"), e.get("epochs")
    if e.get("fine_tune"):
        ft = e["fine_tune"]
        return f"{len(ft.get('val_strehl_k', [])) - 1} epochs, kept epoch {ft.get('best_epoch')}"
    if done is not None and kept is not None and done != kept:
        return f"{done} epochs, kept epoch {kept} (the best on the selection score)"
    return f"{done if done is not None else kept} epochs"


def _budget_end(record: dict) -> str:
    """For a run its passes budget ended: the budget and where the plateau rule stood then."""
    rule = record.get("plateau_rule")
    if record.get("ended_by") != "passes" or not rule:
        return ""
    budget = (record.get("recipe") or {}).get("max_passes")
    return (f" (a budget of {budget:g} passes; the plateau rule had made {rule['lr_decays']} of "
            f"{rule['max_lr_decays']} learning-rate decays and seen {rule['epochs_since_improvement']} "
            f"epochs since its last counted improvement or decay)" if budget is not None else "")


def card_path(preset: str) -> Path:
    """``weights/<preset>/MODEL_CARD.md``."""
    return shipped.weights_dir() / preset / CARD


def _load(path: Path) -> xr.Dataset | None:
    return xr.load_dataset(path, engine="h5netcdf") if path.is_file() else None


def _samples(e: dict, ck: dict) -> tuple[int | None, str]:
    """Training samples seen and how that is known: the run's own count where it records one,
    else estimated from the recipe (epochs × the samples an epoch draws)."""
    rec = e.get("training") or {}
    if rec.get("samples_seen") is not None:
        return int(rec["samples_seen"]), "counted"
    tc, n = ck.get("train_config") or {}, (ck.get("data") or {}).get("n_samples")
    epochs, batch = e.get("epochs_trained") or e.get("epochs"), tc.get("batch_size")
    if not (epochs and batch and n):
        return None, "unknown"
    per_epoch = n if not tc.get("max_steps_per_epoch") else min(n, int(tc["max_steps_per_epoch"]) * int(batch))
    return int(epochs) * per_epoch, "estimated from the recipe"


def _open_loop(name: str, ol: xr.Dataset | None) -> tuple[list[str], list[str]]:
    """(lines of the open-loop table, limitations found in it)."""
    if ol is None or name not in [str(p) for p in ol.predictor.values]:
        return ["Not in the preset's open-loop results (`02_training_open_loop`)."], []
    bins = [str(b) for b in ol.magnitude_bin.values]
    rows = [p for p in ("persistence", "linear", "linear_noise_aware") if p in ol.predictor.values] + [name]
    lines = ["Mirror error of the prediction, RMS nm of M(ŝ − s*) on the held-out split "
             f"({int(ol.attrs.get('n_samples_total', 0))} samples), by R-magnitude bin:", "",
             "| predictor | " + " | ".join(bins) + " |", "|---|" + "---|" * len(bins)]
    for p in rows:
        v = ol.wfe_rms_nm.sel(predictor=p).values
        lines.append(f"| {'**' + p + '**' if p == name else p} | " + " | ".join(f"{x:.1f}" for x in v) + " |")
    return lines, _worse_than_persistence(name, ol) if "persistence" in rows else []


def _worse_than_persistence(name: str, ol: xr.Dataset) -> list[str]:
    """The limitation "worse than persistence" at the bins where it holds: read paired per
    simulation as the decision rule reads (``experiments.open_loop_comparison``: the interval of
    the mean difference of the mirror phase variance wholly above zero), or, on results measured
    before the per-simulation errors were kept, on the pooled RMS, and said so."""
    if "sigma2_nm2" in ol:
        cmp = experiments.open_loop_comparison(ol, "persistence").sel(predictor=name)
        worse = [str(b) for b, w in zip(cmp.magnitude_bin.values, cmp.worse.values) if bool(w)]
        how = "paired over the held-out simulations, 95 % interval above zero"
    else:
        worse = [str(b) for b in ol.magnitude_bin.values if float(ol.wfe_rms_nm.sel(predictor=name, magnitude_bin=b))
                 > float(ol.wfe_rms_nm.sel(predictor="persistence", magnitude_bin=b))]
        how = "pooled RMS, no interval: these results predate the per-simulation errors"
    return [f"worse than persistence (copying the newest frame) in open loop at magnitudes {', '.join(worse)} "
            f"({how})"] if worse else []


def _closed_loop(name: str, hp: xr.Dataset | None) -> tuple[list[str], list[str]]:
    """(lines of the headline-points table, limitations found in it)."""
    if hp is None or name not in [str(c) for c in hp.controller.values]:
        return ["Not in the preset's headline points (`aoc headline-points`)."], []
    refs = headline_points.references(hp)
    lines = [f"Paired K-Strehl gain, per simulation S/S_ref − 1, mean and 95 % CI over {hp.sizes['sim']} simulations "
             "(the network takes over from the integrator at the switch frame):", "",
             "| point | K Strehl | " + " | ".join(f"vs {r}" for r in refs) + " | vs best linear |",
             "|---|---|" + "---|" * (len(refs) + 1)]
    limits = []
    for g in headline_points.point_gains(hp, [name]):
        where = POINT_TEXT.get(g.point, g.point)
        cells = [headline_points.gain_text(g, r) for r in refs] + [
            f"{headline_points.gain_text(g, g.best_linear)} ({g.best_linear})" if g.best_linear else "—"]
        lines.append(f"| {where} | {100 * float(np.mean(g.strehl_k)):.1f} % | " + " | ".join(cells) + " |")
        if "integrator" in g.vs and g.vs["integrator"].hi < 0:
            limits.append(f"loses to the POL integrator at {where} ({g.vs['integrator'].text()})")
    return lines, limits


def network_card(e: dict, ol: xr.Dataset | None = None, hp: xr.Dataset | None = None) -> str:
    """One network's card (Markdown, starting with a level-2 heading) from its manifest entry
    ``e``, the preset's open-loop results ``ol`` and headline points ``hp`` (None: absent)."""
    preset, model = shipped.split_name(e["name"])
    ck = load_checkpoint(shipped.weights_dir() / e["file"])
    reg = registry.entry(model)
    tc, data, mc = ck.get("train_config") or {}, ck.get("data") or {}, e.get("model_config") or {}
    samples, how = _samples(e, ck)
    n_valid = int(ck["mask"].sum()) if "mask" in ck else data.get("n_valid_subapertures", "?")
    n_train = data.get("n_samples")
    stopped = e.get("stopped_by", "not recorded")
    record, ft = e.get("training") or {}, e.get("fine_tune")
    if ft is not None:
        converged = fine_tune_converged(ft.get("config") or {}, len(ft.get("val_strehl_k") or []) - 1)
    else:
        # an entry without a training record (shipped before runs recorded how they ended) had
        # no plateau rule to meet: zoo.shipped._training_end calls it early-stopped or not converged
        converged = record.get("converged") is True
    camp = e.get("campaign") or {}
    lines = [f"## `{e['name']}`" + (f": {reg.label}" if reg else ""), ""]
    lines += ["| | |", "|---|---|",
              f"| architecture | {'ConvLSTM' if e['kind'] == 'lstm' else 'dense CNN'}, "
              + ", ".join(f"{k} {v}" for k, v in sorted(mc.items())) + f"; {e.get('parameters', '?'):,} parameters |",
              f"| input | the last {ck.get('history', mc.get('history'))} frames of POL slopes as 2-channel "
              f"{mc.get('n_sub', '?')}×{mc.get('n_sub', '?')} maps (x, y; zero outside the "
              f"{n_valid} valid subapertures), divided by scale_arcsec = "
              f"{float(ck['scale_arcsec']):.4f} arcsec |",
              f"| output | the POL slopes {ck.get('lead', '?')} frames ahead (the loop's delay), same units |",
              f"| training data | campaign `{camp.get('preset')}` (seed {camp.get('seed')}, {camp.get('n_sims')} "
              f"simulations, id {camp.get('campaign_id')})"
              + (f", split {data['split']}: {n_train} samples |" if n_train is not None else " |"),
              "| recipe | " + _recipe(e, tc) + " |",
              f"| training ended | {stopped}; {_epochs(e)}"
              + (f"; {samples:,} samples seen ({how})" if samples is not None and not e.get("fine_tune") else "")
              + (f", {samples / n_train:.2f} passes over the training split" if samples and n_train
                 and not e.get("fine_tune") else "")
              + _budget_end(record)
              + f"; {'converged' if converged else '**not converged**'} "
              f"(the rule: {FINE_TUNE_RULE if e.get('fine_tune') else CONVERGENCE_RULE}) |",
              f"| code | commit {e.get('code_commit') or 'not recorded'}"
              + (" (**uncommitted changes**)" if str(e.get("code_commit") or "").endswith("+dirty") else "") + " |",
              f"| load | `aocompanion.load_controller({e['name']!r})` (a controller for `AOSystem.run`), "
              f"`aocompanion.load_predictor({e['name']!r})` (the torch module) |"]
    if e.get("fine_tune"):
        ft = e["fine_tune"]
        lines.append(f"| closed-loop fine-tune | from `{Path(str(ft.get('init', '?'))).name}`, {ft.get('method', '')}; "
                     f"validation K Strehl by epoch {', '.join(f'{x:.3f}' for x in ft.get('val_strehl_k', []))} |")
    ol_lines, ol_limits = _open_loop(model, ol)
    cl_lines, cl_limits = _closed_loop(model, hp)
    lines += ["", "**Open loop.** " + ol_lines[0], *ol_lines[1:], "", "**Closed loop.** " + cl_lines[0], *cl_lines[1:]]
    limits = ([] if converged else ["training did not converge (see *training ended*): its numbers are not a verdict "
                                    "on the method"]) + ol_limits + cl_limits
    if str(e.get("code_commit") or "").endswith("+dirty"):
        limits.append("trained from uncommitted code: the commit it names is not exactly the code that made it")
    lines += ["", "**Intended use.** Predictive control of the simulated Gemini-like 8 m system this campaign was "
              "made with (the `gemini` system configuration: 16×16 Shack-Hartmann, 800 Hz, two frames of delay), in "
              "pseudo-open loop after the integrator has closed the loop, at the campaign's conditions (R magnitudes "
              "8–16, its r0, L0 and wind ranges). Not for another geometry, frame rate or delay without retraining.",
              "", "**Limitations.** " + ("; ".join(limits) + "." if limits else "none found in the results above.")]
    return "\n".join(lines)


def write_cards(preset: str) -> Path:
    """Write ``weights/<preset>/MODEL_CARD.md``: one card per shipped network of ``preset``
    (manifest order), from the preset's results; returns its path. ValueError when the preset
    ships no network."""
    paths.check_preset(preset)
    nets = [e for e in shipped.list_models(preset) if e["type"] == "network"]
    if not nets:
        raise ValueError(f"preset = {preset!r} ships no network (see aoc models)")
    res = paths.results_dir(preset)
    ol, hp = _load(res / "02_training_open_loop.nc"), _load(res / "headline_points.nc")
    head = [f"# Model cards: the shipped networks of preset `{preset}`", "",
            "Generated by `aoc models --cards` from the weights manifest, each checkpoint and the preset's results "
            f"(`results/{preset}/02_training_open_loop.nc`, `results/{preset}/headline_points.nc`); do not edit.",
            f"The results were made on: {hp.attrs.get('cpu') if hp is not None else 'no headline points yet'}.", ""]
    text = "\n".join(head + ["\n\n".join(network_card(e, ol, hp) for e in nets), ""])
    path = card_path(preset)
    path.write_text(text)
    log.info("wrote %d model cards to %s", len(nets), path)
    return path
