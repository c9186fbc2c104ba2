"""Campaign sizes: ``smoke`` (tests, seconds), ``quick`` (CPU training), ``paper`` (design §3 scale).

Each preset is a :class:`Campaign` plus the name of the system preset and its overrides; all
three use the Gemini system of design §1 and the design §1 parameter distributions.

- ``smoke``: 4 simulations of 160 frames (burn-in 40, 2 windows of 40 frames, 19 samples per
  window), in chunks of 2 — a few seconds, for tests and notebook checks only. Its windows are
  shorter than the paper's but keep room for the 20 + 2 frames a sample needs.
- ``quick``: QUICK_N_SIMS simulations, full design §3 timing (500 frames, 5 windows of 50). See
  the constant for why that many.
- ``medium``: MEDIUM_N_SIMS = 2 000 simulations (10× quick), the same timing, in chunks of 16:
  the largest campaign these 2-core machines make in well under an hour (~25 min at the
  measured 74-101 sims/min), for the paper-width networks.
- ``paper``: 20 000 simulations → 100 000 windows, in chunks of 32 (larger batches keep a GPU
  busy; 625 chunks spread over a cluster).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from aocompanion.data.campaign import Campaign
from aocompanion.sim.config import preset

# quick: 200 simulations → 1 000 windows → 29 000 samples (≈ 23 000 for training after the
# 80/10/10 split, fewer out-of-lock faint windows). Why 200: (1) the quick *training* preset
# runs a few thousand optimiser steps of batch 32 on a 2-core CPU, i.e. it sees ~10^5 samples,
# so ~2·10^4 distinct training samples make a few epochs without the network memorising a small
# set; (2) 160 training simulations still cover the 4-dimensional space of r0, wind speeds and
# magnitude with ~20 simulations per magnitude unit, enough for the Strehl-vs-magnitude trend;
# (3) the campaign must fit the design §7 one-hour budget on a 2-core laptop beside training and
# the figures. Measured (``aoc bench dataset``, 2-core machine shared with other jobs, load 3-6):
# one worker process simulates 25 sims/min (batch 8, one thread; ~50 sims/min when the machine
# was quieter), the 2-worker cluster end to end 8.5 sims/min under that load — so 200
# simulations take ~4 min on an idle 2-core laptop and ~25 min on a heavily shared one.
QUICK_N_SIMS = 200
MEDIUM_N_SIMS = 2_000
PAPER_N_SIMS = 20_000


@dataclass(frozen=True)
class CampaignPreset:
    """A named campaign size: the campaign and the system it runs on."""
    name: str
    campaign: Campaign
    system_preset: str = "gemini"
    system_overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    def build(self, n_sims: int | None = None, seed: int | None = None, sims_per_chunk: int | None = None):
        """(Campaign, SystemConfig) with optional overrides of size, seed and chunking."""
        kw: dict[str, Any] = {}
        if n_sims is not None:
            kw["n_sims"] = n_sims
        if seed is not None:
            kw["seed"] = seed
        if sims_per_chunk is not None:
            kw["sims_per_chunk"] = sims_per_chunk
        campaign = self.campaign.with_overrides(**kw) if kw else self.campaign
        return campaign, preset(self.system_preset, self.system_overrides or None)


PRESETS: dict[str, CampaignPreset] = {
    "smoke": CampaignPreset(
        "smoke", Campaign(n_sims=4, sims_per_chunk=2, steps=160, burn_in=40, n_windows=2, window_frames=40),
        description="4 short simulations: tests and notebook checks only"),
    "quick": CampaignPreset(
        "quick", Campaign(n_sims=QUICK_N_SIMS, sims_per_chunk=8),
        description=f"{QUICK_N_SIMS} simulations x 5 windows of 50 frames: CPU training of the quick preset"),
    "medium": CampaignPreset(
        "medium", Campaign(n_sims=MEDIUM_N_SIMS, sims_per_chunk=16),
        description=f"{MEDIUM_N_SIMS} simulations x 5 windows of 50 frames (10x quick): the paper-width networks on CPU"),
    "paper": CampaignPreset(
        "paper", Campaign(n_sims=PAPER_N_SIMS, sims_per_chunk=32),
        description="20 000 simulations x 5 windows = 100 000 windows (design §3): GPU or cluster"),
}


def campaign_preset(name: str) -> CampaignPreset:
    if name not in PRESETS:
        raise ValueError(f"unknown campaign preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
