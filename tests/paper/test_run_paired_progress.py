"""The paired runs' progress bar tells the truth: it advances every frame, in loop frames,
and ends exactly at its total (it used to move once a batch, at the batch's end)."""

from __future__ import annotations

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.reference import Oracle
from aocompanion.paper import experiments as E
from aocompanion.sim.config import preset
from aocompanion.sim.params import SimParams


def test_the_bar_counts_every_frame_of_every_run_to_its_total(monkeypatch):
    bars = []

    class Recorder(E.tqdm):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.updates = []
            bars.append(self)

        def update(self, n=1):
            self.updates.append(n)
            return super().update(n)

    monkeypatch.setattr(E, "tqdm", Recorder)
    monkeypatch.setenv("AOC_COMPILE", "0")
    cfg = preset("gemini")
    controllers = {"integrator": lambda s: POLIntegrator(0.35), "gain_half": lambda s: POLIntegrator(0.5),
                   "oracle": lambda s: Oracle()}
    steps, switch, B = 12, 5, 3
    for shared in (True, False):
        E.run_paired(cfg, SimParams.from_config(cfg, batch=B, seed=0, magnitude=10.0), controllers, steps=steps,
                     switch_frame=switch, batch=2, progress=False, shared_warmup=shared)
        bar = bars[-1]
        assert sum(bar.updates) == bar.total, (shared, sum(bar.updates), bar.total)
        if shared:  # two batches, one update a frame each
            assert len(bar.updates) == 2 * steps
            # the references run from frame 0 and the fork after the switch: never more than
            # every controller's frames
            assert bar.total <= B * steps * len(controllers)
        else:
            assert bar.total == B * steps * len(controllers)
