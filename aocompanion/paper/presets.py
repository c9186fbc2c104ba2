"""A workload preset, whole: every size one name sets, from the campaign to the shipped set.

``smoke``, ``quick``, ``medium`` and ``paper`` each size five things, and each size lives beside
the work it sizes, in the layer that does it (the lower layers cannot see this one): the campaign
(:mod:`aocompanion.data.presets`), the networks and their training
(:mod:`aocompanion.train.presets`), the figures' experiments
(:data:`aocompanion.paper.experiments.EXPERIMENT_PRESETS`, with the networks a preset trains
beyond the paper's pair, ``SECOND_PAIR``), the closed-loop fine-tunes
(``CLOSED_LOOP_TRAINING``) and the shipped set (:mod:`aocompanion.zoo.shipped`). :func:`preset`
puts them together under one name, so a notebook, ``aoc reproduce`` or a reader gets one object;
:func:`describe` tabulates them. The system configuration (``sim.config.preset``, "gemini") is
another notion: what is simulated, not how much.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from aocompanion.artefacts import paths
from aocompanion.data.presets import PRESETS as CAMPAIGN_PRESETS, CampaignPreset
from aocompanion.paper.experiments import CLOSED_LOOP_TRAINING, EXPERIMENT_PRESETS, SECOND_PAIR, ExperimentPreset
from aocompanion.train.presets import PRESETS as TRAIN_PRESETS, TrainPreset
from aocompanion.zoo.shipped import COMPLETE_SETS, SHIPPED_PRESETS

NAMES = paths.PRESETS


@dataclass(frozen=True)
class Preset:
    """Everything preset ``name`` sizes.

    campaign : the training campaign (simulations, frames, windows, seed).
    training : network widths and the open-loop training recipe.
    experiments : the figures' sample sizes and the dense networks' engine.
    closed_loop : the closed-loop fine-tunes (``aoc train --closed-loop`` options and which networks).
    second_pair : networks trained beyond the paper's pair, by the pair member they stand beside.
    shipped : what the repository ships for it (empty: nothing; its networks are trained by
        ``aoc reproduce``).
    """

    name: str
    campaign: CampaignPreset
    training: TrainPreset
    experiments: ExperimentPreset
    closed_loop: Mapping[str, Any]
    second_pair: Mapping[str, str] = field(default_factory=dict)
    shipped: tuple[str, ...] = ()

    @property
    def fine_tune_options(self) -> list[str]:
        """The closed-loop fine-tune's ``aoc train --closed-loop`` options (``closed_loop`` less
        its ``models``), as ``20_closed_loop_training`` and ``tools/converge_medium.sh`` pass them."""
        out = []
        for k, v in self.closed_loop.items():
            if k != "models":
                out += [f"--{k.replace('_', '-')}", str(v)]
        return out

    @property
    def ships_weights(self) -> bool:
        return bool(self.shipped)

    @property
    def results_dir(self) -> Path:
        return paths.results_dir(self.name, create=False)

    @property
    def figures_dir(self) -> Path:
        return paths.figures_dir(self.name)

    @property
    def campaign_store(self) -> Path:
        return paths.campaign_store(self.name)


def preset(name: str) -> Preset:
    """The preset ``name`` (one of :data:`NAMES`); ValueError naming the choices otherwise."""
    paths.check_preset(name)
    return Preset(name=name, campaign=CAMPAIGN_PRESETS[name], training=TRAIN_PRESETS[name],
                  experiments=EXPERIMENT_PRESETS[name], closed_loop=dict(CLOSED_LOOP_TRAINING[name]),
                  second_pair=dict(SECOND_PAIR.get(name, {})),
                  shipped=tuple(COMPLETE_SETS.get(name, ())) if name in SHIPPED_PRESETS else ())


def describe() -> str:
    """A Markdown table of what each preset sizes."""
    rows = ["| preset | campaign | dense CNN, ConvLSTM | figures | closed-loop fine-tunes | shipped |",
            "|---|---|---|---|---|---|"]
    for name in NAMES:
        p = preset(name)
        t, e, cl = p.training, p.experiments, p.closed_loop
        rows.append(f"| {name} | {p.campaign.campaign.n_sims} simulations "
                    f"| {t.dense.blocks}x{t.dense.layers}x{t.dense.width}, encoder {t.lstm.encoder}; batch {t.batch_size}, "
                    f"{'linear skip' if t.linear_skip else 'newest-frame skip'} "
                    f"| {e.n_sims} simulations a point, {e.steps} frames "
                    f"| {', '.join(cl['models'])}: {cl['epochs']} x {cl['updates_per_epoch']} updates "
                    f"| {f'{len(p.shipped)} artefacts' if p.shipped else 'none'} |")
    return "\n".join(rows)
