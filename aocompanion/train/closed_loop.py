"""Closed-loop fine-tuning: train a predictor on the residual wavefront of the loop it closes,
by back-propagation through the simulated loop (:mod:`aocompanion.sim.differentiable`).

One update: B simulations drawn from the campaign's Table-1 distributions (a fresh draw per
update: the parameters of update ``u`` of epoch ``e`` are those of campaign seed
``seed · 2**20 + e · 2**12 + u``, so the training distribution is the campaign's and never the
validation's), the POL integrator until ``switch_frame``, the network for ``settle_frames``
without gradient (the window starts from a state of the network's own loop: truncated
back-propagation), then the loss — mean residual phase variance at K band (−log Maréchal
Strehl) plus ``command_penalty`` × mean squared command — over ``frames`` frames, and one Adam
step. After every epoch the network closes the loop on ``val_sims`` held-out simulations
(another campaign seed) for ``val_steps`` frames with the ordinary, no-grad
:meth:`AOSystem.run`, and the mean K Strehl is the validation score (``best.pt``: the highest).

Resumption is bit-identical: everything random is a function of counters (the simulations'
seeds and parameters of each update), so the state is the network, the optimiser, the
counters and the metrics; ``last.pt`` is written after every update.

The checkpoints are predictor checkpoints (:mod:`aocompanion.models.weights`): they load as
controllers (``control.learned.load_controller``) and ship (``aoc ship``) like any other.

``init`` may also be a fitted linear MMSE predictor file (``aoc fit-linear``'s ``linear.pt``):
its filter taps become the trained parameters
(:class:`~aocompanion.control.trainable_linear.TrainableLinearPredictor`) and the checkpoints
hold kind ``"linear"``; the best taps are also written as a plain linear predictor file,
``<out>/linear.pt``, usable wherever a fitted one is.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.learned import controller_from_model
from aocompanion.control.linear import LinearPredictiveController, LinearPredictor
from aocompanion.control.trainable_linear import TrainableLinearPredictor
from aocompanion.data.campaign import ParameterDistributions, draw_parameters
from aocompanion.models.weights import CheckpointError, load_checkpoint, predictor_from_checkpoint
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.differentiable import rollout
from aocompanion.sim.loop import AOSystem
from aocompanion.train.checkpoint import RUN_FILES
from aocompanion.train.run import TrainingRun, write_metrics_csv

CLOSED_LOOP_FILES = RUN_FILES + ("linear.pt",)  # a fine-tuned linear predictor's taps

log = logging.getLogger(__name__)

METRICS = ("epoch", "updates", "train_loss", "train_strehl_marechal", "val_strehl_k", "seconds")

# A fine-tune counts as converged when it ran at least CONVERGED_UPDATES updates and was scored on
# at least CONVERGED_VAL_SIMS held-out closed loops: 8 swung by +-0.02 K Strehl from epoch to
# epoch, more than the differences it selects on (docs/training.md). It has no plateau rule.
CONVERGED_UPDATES = 1000
CONVERGED_VAL_SIMS = 32


def fine_tune_converged(config: dict, epochs_done: int) -> bool:
    """Whether a fine-tune of ``ClosedLoopConfig`` fields ``config`` (a dict, as checkpoints and
    the manifest hold it) that ran ``epochs_done`` epochs meets the rule above."""
    updates = int(epochs_done) * int(config.get("updates_per_epoch") or 0)
    return updates >= CONVERGED_UPDATES and int(config.get("val_sims") or 0) >= CONVERGED_VAL_SIMS


@dataclass(frozen=True)
class ClosedLoopConfig:
    """A closed-loop fine-tune.

    frames : K, frames of the differentiated window (>= 1; 10-50 in practice).
    settle_frames : the network's own frames before the window, without gradient (>= 0).
    switch_frame : frames of the POL integrator (gain 0.35) before the network (>= 1).
    batch : simulations per update (>= 1).
    updates_per_epoch, epochs : (>= 1).
    lr : Adam learning rate (> 0; a fine-tune: small).
    command_penalty : weight of the mean squared command, per nm² (>= 0).
    noise : photon noise on (straight-through in the backward pass).
    seed : training draws (campaign seeds ``seed · 2**20 + …``, module docstring).
    val_sims, val_steps, val_seed : the held-out closed loops scored after every epoch.
    """

    frames: int = 20
    settle_frames: int = 10
    switch_frame: int = 100
    batch: int = 4
    updates_per_epoch: int = 20
    epochs: int = 5
    lr: float = 1e-5
    command_penalty: float = 0.0
    noise: bool = True
    seed: int = 1
    val_sims: int = 8
    val_steps: int = 300
    val_seed: int = 40_000

    def __post_init__(self) -> None:
        for name, low in (("frames", 1), ("settle_frames", 0), ("switch_frame", 1), ("batch", 1),
                          ("updates_per_epoch", 1), ("epochs", 1), ("val_sims", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or v < low:
                raise ValueError(f"ClosedLoopConfig.{name} must be an integer >= {low}, got {v!r}")
        if not self.val_steps > self.switch_frame:
            raise ValueError(f"ClosedLoopConfig.val_steps = {self.val_steps} must be > switch_frame = {self.switch_frame}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"ClosedLoopConfig.lr must be a finite number > 0, got {self.lr!r}")
        if not (self.command_penalty >= 0 and math.isfinite(self.command_penalty)):
            raise ValueError(f"ClosedLoopConfig.command_penalty must be a finite number >= 0, got {self.command_penalty!r}")


def _linear_predictor_file(path: str | Path):
    """The :class:`LinearPredictor` in ``path`` when it is a fitted linear predictor file, else
    None (a predictor checkpoint or a training directory)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a torch file: predictor_from_checkpoint names the problem
        return None
    if not (isinstance(data, dict) and data.get("format") == "aocompanion.linear_predictor/1"):
        return None

    return LinearPredictor.load(path)  # checksum and finiteness checked


def _draw(seed: int, n: int):
    return draw_parameters(ParameterDistributions(), seed, range(n)).to_sim_params()


class ClosedLoopTrainer(TrainingRun):
    """Fine-tunes the network of ``init`` (a predictor checkpoint or training directory) in
    closed loop on ``system``; checkpoints and ``metrics.csv`` in ``out_dir`` (the run's start
    and epoch commit: :class:`~aocompanion.train.run.TrainingRun`)."""

    run_files = held_files = CLOSED_LOOP_FILES
    what = "closed-loop run"
    resume_keys = ("opt_p",)  # the record (closed_loop: updates, curve, best) stays in best.pt

    def __init__(self, config: ClosedLoopConfig, init: str | Path, out_dir: str | Path, system=None,
                 progress: bool = True) -> None:

        self.config, self.out_dir, self.progress = config, Path(out_dir), progress
        self.system = system or AOSystem.cached(system_preset())
        delay = int(self.system.context.loop_delay)
        if config.frames + config.settle_frames <= delay:
            # the network's first command (at the switch) reaches the mirror `delay` frames later:
            # a window ending before that depends on nothing the network did, and has no gradient
            raise ValueError(f"--frames + --settle-frames (ClosedLoopConfig) = {config.frames} + {config.settle_frames} "
                             f"must be > the loop delay, {delay} frames: the network's first command reaches the "
                             f"mirror {delay} frames after the switch, after a window this short ends")
        self.init_path = str(init)
        init_dir = Path(init).resolve() if Path(init).is_dir() else Path(init).resolve().parent
        if init_dir == self.out_dir.resolve():
            raise ValueError(f"--out {out_dir} is where --init {init} lives: the fine-tune writes best.pt and "
                             f"last.pt there; give it a directory of its own")
        linear = _linear_predictor_file(init)
        if linear is not None:

            self.model = TrainableLinearPredictor(linear)
            self.init_ck = {"kind": "linear", "model_config": {"history": linear.history, "lead": linear.lead,
                                                               "structure": linear.structure},
                            "mask": None, "scale_arcsec": None, "history": linear.history, "lead": linear.lead,
                            "train_config": {}}
            self.controller = LinearPredictiveController(self.model, name="linear")
        else:
            self.model, self.init_ck = predictor_from_checkpoint(init)
            self.controller = controller_from_model(self.model, float(self.init_ck["scale_arcsec"]), self.init_ck["kind"])
        self.opt = torch.optim.Adam(self.model.parameters(), lr=config.lr)
        self.epoch = self.update = 0
        self.sums = {"loss": 0.0, "strehl": 0.0, "n": 0, "seconds": 0.0}
        self.rows: list[dict] = []
        self.best_val = -math.inf
        self.sittings: list[dict] = []

    # -- state ---------------------------------------------------------------------------
    def _payload(self) -> dict:
        ck = self.init_ck
        return {"kind": ck["kind"], "model_config": ck["model_config"], "mask": ck["mask"],
                "scale_arcsec": ck["scale_arcsec"], "history": ck.get("history"), "lead": ck.get("lead"),
                "model": self.model.state_dict(), "opt_p": self.opt.state_dict(),
                "train_config": {**(ck.get("train_config") or {}), "closed_loop": dataclasses.asdict(self.config)},
                "precision": "fp32", "epoch": self.epoch,
                "closed_loop": {"update": self.update, "sums": dict(self.sums), "rows": [dict(r) for r in self.rows],
                                "best_val": self.best_val, "init": self.init_path},
                "sittings": [dict(r) for r in self.sittings],
                **({"linear": self.model.to_predictor().state_dict()} if ck["kind"] == "linear" else {})}

    def _save(self, name: str) -> None:
        super()._save(name)
        if name == "best.pt" and self.init_ck["kind"] == "linear":
            self.model.to_predictor().save(self.out_dir / "linear.pt")

    def resume_from(self, path: Path) -> None:
        ck = load_checkpoint(path)
        state = ck.get("closed_loop")
        if state is None or "opt_p" not in ck:
            raise CheckpointError(f"{path} is not a closed-loop training checkpoint (no optimiser or closed-loop state)")
        saved = ck["train_config"].get("closed_loop", {})
        mine = dataclasses.asdict(self.config)
        # ``epochs`` may grow: a resumed run continues up to the new number
        if {k: v for k, v in saved.items() if k != "epochs"} != {k: v for k, v in mine.items() if k != "epochs"}:
            raise CheckpointError(f"{path} was trained with another closed-loop configuration ({saved}); resume with "
                                  f"the same settings or train into another directory")
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["opt_p"])
        self.epoch, self.update = int(ck["epoch"]), int(state["update"])
        self.sums, self.rows, self.best_val = dict(state["sums"]), [dict(r) for r in state["rows"]], float(state["best_val"])
        self.restore_sittings(ck)

    # -- work ----------------------------------------------------------------------------
    def train_step(self) -> tuple[float, float]:
        """One update; returns (loss, mean Maréchal Strehl of the window)."""
        c = self.config
        params = _draw(c.seed * 2**20 + self.epoch * 2**12 + self.update, c.batch)
        self.model.train()
        self.controller.trainable = True
        r = rollout(self.system, params, self.controller, c.frames, settle_frames=c.settle_frames,
                    switch_frame=c.switch_frame, warmup=POLIntegrator(self.system.cfg.loop.gain), noise=c.noise,
                    command_penalty=c.command_penalty)
        self.opt.zero_grad(set_to_none=True)
        r.loss.backward()
        loss = float(r.loss.detach())
        if not math.isfinite(loss):
            raise RuntimeError(f"closed-loop training diverged at epoch {self.epoch + 1}, update {self.update + 1}: "
                               f"loss {loss}; the previous checkpoint in {self.out_dir} is kept")
        self.opt.step()
        self.controller.trainable = False
        self.model.eval()
        return loss, float(r.strehl_marechal.mean())

    def validate(self) -> float:
        """Mean K Strehl of the network's closed loop on the held-out simulations."""
        c = self.config
        params = _draw(c.val_seed, c.val_sims)
        self.model.eval()
        self.controller.trainable = False
        ds = self.system.run(params, self.controller, steps=c.val_steps, burn_in=c.switch_frame,
                             warmup=POLIntegrator(0.35), switch_frame=c.switch_frame, record_frames=[])
        return float(ds.strehl_k.mean())

    def fit(self, resume: bool | str = False, stop_after_updates: int | None = None,
            overwrite: bool = False) -> list[dict]:
        """Train to ``config.epochs``; ``resume`` True / "if-present" continues ``last.pt``;
        ``overwrite``: a new run replaces the run files already in ``out_dir``.
        ``stop_after_updates``: stop (as if killed) after that many updates of this call."""
        from aocompanion.artefacts.progress import tqdm

        self.start(resume, overwrite)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        c, done = self.config, 0
        if not self.rows and self.update == 0 and self.epoch == 0:
            self.rows.append({"epoch": 0, "updates": 0, "train_loss": math.nan, "train_strehl_marechal": math.nan,
                              "val_strehl_k": self.validate(), "seconds": 0.0})  # the starting point
            self.best_val = self.rows[0]["val_strehl_k"]
            self._save("best.pt")
            self._write_metrics()
        while self.epoch < c.epochs:
            bar = tqdm(total=c.updates_per_epoch, initial=self.update, desc=f"closed-loop epoch {self.epoch + 1}/{c.epochs}",
                       disable=not self.progress, leave=False)
            while self.update < c.updates_per_epoch:
                t0 = time.perf_counter()
                loss, strehl = self.train_step()
                self.update += 1
                self.sums = {"loss": self.sums["loss"] + loss, "strehl": self.sums["strehl"] + strehl,
                             "n": self.sums["n"] + 1, "seconds": self.sums["seconds"] + time.perf_counter() - t0}
                self._save("last.pt")
                bar.set_postfix(loss=f"{loss:.4g}", strehl=f"{strehl:.3f}")
                bar.update(1)
                done += 1
                if stop_after_updates is not None and done >= stop_after_updates:
                    bar.close()
                    return self.rows
            bar.close()
            val = self.validate()
            n = max(self.sums["n"], 1)
            self.epoch += 1
            self.rows.append({"epoch": self.epoch, "updates": self.epoch * c.updates_per_epoch,
                              "train_loss": self.sums["loss"] / n, "train_strehl_marechal": self.sums["strehl"] / n,
                              "val_strehl_k": val, "seconds": self.sums["seconds"]})
            log.info("closed-loop epoch %d: %s", self.epoch, self.rows[-1])
            self.update, self.sums = 0, {"loss": 0.0, "strehl": 0.0, "n": 0, "seconds": 0.0}
            improved = val > self.best_val
            if improved:
                self.best_val = val
            self.commit_epoch(improved)
        return self.rows

    def _write_metrics(self) -> None:
        write_metrics_csv(self.out_dir / "metrics.csv", self.rows, METRICS)
