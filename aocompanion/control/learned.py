"""Closed-loop controllers wrapping trained predictors (design §2).

u(t) = M ŝ(t+2), with ŝ(t+2) = P(POL slopes up to t), no extra gain. The predictors work
on normalised 2-channel maps: ``map = slopes_to_maps(pol_slopes) / scale_arcsec``, and
their output is turned back with ``maps_to_slopes(prediction * scale_arcsec)``; commands
are in nm (M: nm per arcsec). Everything runs batched over the B simulations of the loop
under ``torch.no_grad``, except where ``trainable`` is set and autograd is on: then the
eager network runs with gradients, for closed-loop training through the differentiable loop
(:mod:`aocompanion.sim.differentiable`).

``runtime`` / ``precision`` / ``threads`` choose the engine that runs the network
(:mod:`aocompanion.models.runtime`; CPU only): the default eager fp32 calls the module itself,
bit for bit as before; ``runtime="openvino", precision="bf16", threads=1`` is the fastest batch-1
engine measured on the AMX machine (``aoc bench infer``). fp32 runtimes stay batch-invariant
(within 1e-5 of eager); a reduced precision is accepted for the loop when
:func:`closed_loop_parity` finds its K Strehl within 0.002 of fp32 on paired runs.
"""

from __future__ import annotations

import logging
import os

import torch
from torch import nn

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.linear import LinearPredictiveController, LinearPredictor
from aocompanion.models.convlstm import ConvLSTMPredictor
from aocompanion.models.dense import DenseCNN
from aocompanion.models.history import push_history
from aocompanion.models.runtime import CompiledPredictor, RuntimeSpec, compile_predictor, full_history_state
from aocompanion.models.weights import CheckpointError, load_checkpoint, predictor_from_checkpoint, resolve_checkpoint
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import ControlContext, Observation

log = logging.getLogger(__name__)


def controller_runtime(runtime: str = "eager", precision: str = "fp32", threads: int | None = None) -> RuntimeSpec:
    """The engine of a learned controller: a valid ``RuntimeSpec``, and not int8."""
    spec = RuntimeSpec(runtime, precision, threads)  # validates the three
    if spec.precision == "int8":
        raise ValueError("controller precision 'int8' needs calibration data, which a controller "
                         "does not have; use 'fp32' or 'bf16'")
    return spec


class _LearnedController:
    """Shared part: normalisation, slopes <-> maps, the command matrix."""
    latency: int | None = None

    def __init__(self, model: nn.Module, scale_arcsec: float, name: str, runtime: str = "eager",
                 precision: str = "fp32", threads: int | None = None) -> None:
        if not scale_arcsec > 0:
            raise ValueError(f"scale_arcsec must be > 0, got {scale_arcsec!r}")
        self.model = model.eval()
        self.scale_arcsec = float(scale_arcsec)
        self.name = name
        self.runtime = controller_runtime(runtime, precision, threads)
        self._compiled: CompiledPredictor | None = None
        self.context: ControlContext | None = None
        self.batch = 0
        self.trainable = False  # set by closed-loop training: steps keep the autograd graph

    def identity(self) -> str:
        """The name, with the engine when it is not the module itself (results' controllers_json)."""
        return self.name if self.runtime.is_reference else f"{self.name} ({self.runtime.label})"

    def _grad(self):
        """The autograd mode of a step: on only for a trainable eager controller."""
        if self.trainable and not self.runtime.is_reference:
            raise ValueError(f"controller {self.name!r}: closed-loop training runs the eager fp32 network, "
                             f"not runtime {self.runtime.label!r}")
        return torch.set_grad_enabled(self.trainable and torch.is_grad_enabled())

    def reset(self, context: ControlContext, batch: int) -> None:
        mask = context.valid_subapertures.to(torch.bool).cpu()
        model_mask = self.model.mask.reshape(mask.shape[-2:]).cpu() > 0.5 \
            if self.model.mask.numel() == mask.numel() else None
        if model_mask is None or not torch.equal(model_mask, mask):
            raise ValueError(f"controller {self.name!r}: the model was trained on a different "
                             f"valid-subaperture mask than the simulator's "
                             f"({int(self.model.mask.sum())} vs {int(mask.sum())} valid)")
        if not self.runtime.is_reference and context.device.type != "cpu":
            raise ValueError(f"controller {self.name!r}: runtime {self.runtime.label!r} runs on the CPU, "
                             f"the loop is on {context.device}; use runtime='eager', precision='fp32' there")
        self.context = context
        self.batch = int(batch)
        self.model.to(context.device)
        self.M = context.command_matrix.to(device=context.device, dtype=torch.float32)
        if not self.runtime.is_reference and self._compiled is None:
            # compiled once per controller; runtimes with static shapes add one per batch size
            self._compiled = compile_predictor(self.model, self.runtime)

    def _to_maps(self, slopes: torch.Tensor) -> torch.Tensor:
        return self.context.slopes_to_maps(slopes.to(torch.float32)) / self.scale_arcsec

    def _to_command(self, prediction: torch.Tensor) -> torch.Tensor:
        slopes = self.context.maps_to_slopes(prediction * self.scale_arcsec)  # [B, n_slopes] arcsec
        return slopes @ self.M.T  # [B, n_act] nm

    def _pol(self, obs: Observation) -> torch.Tensor:
        if self.context is None:
            raise RuntimeError(f"controller {self.name!r}: call reset() before step()")
        if obs.pol_slopes is None:
            raise ValueError(f"controller {self.name!r} needs POL slopes (latency must not be 0)")
        if obs.pol_slopes.shape[0] != self.batch:
            raise ValueError(f"controller {self.name!r} was reset for batch {self.batch}, "
                             f"got {obs.pol_slopes.shape[0]} slope vectors")
        return obs.pol_slopes


class DenseController(_LearnedController):
    """Dense CNN in the loop: keeps the last T normalised frames per simulation.

    Before T frames exist (the first T-1 calls after ``reset``), the history is padded by
    repeating the oldest frame available — the choice that keeps the input looking like a
    (frozen) stretch of real data rather than zeros, which the network never saw. design §2
    runs the integrator for the first 100 frames, so in the paper's protocol the padding
    only matters if a dense controller is used from frame 0.
    """

    def __init__(self, model: DenseCNN, scale_arcsec: float, name: str = "dense", **runtime) -> None:
        super().__init__(model, scale_arcsec, name, **runtime)
        self.history = int(model.config.history)
        self.buffer: torch.Tensor | None = None  # [B, T, 2, n, n], newest last

    def reset(self, context: ControlContext, batch: int) -> None:
        super().reset(context, batch)
        self.buffer = None

    def observe(self, obs: Observation) -> None:
        """Add the frame to the history without a forward pass (its command would be unused:
        ``control.switch.watch``). The network is stateless beyond the history, so the commands
        that follow are the same bit for bit as after ``step``."""
        with self._grad():
            self.buffer = push_history(self.buffer, self._to_maps(self._pol(obs)), self.history)

    def step(self, obs: Observation) -> torch.Tensor:
        with self._grad():
            frame = self._to_maps(self._pol(obs))  # [B, 2, n, n]
            self.buffer = push_history(self.buffer, frame, self.history)
            b, t, c, h, w = self.buffer.shape
            x = self.buffer.reshape(b, t * c, h, w)
            prediction = self.model(x) if self._compiled is None else self._compiled(x)[0]
            return self._to_command(prediction)


class LSTMController(_LearnedController):
    """ConvLSTM in the loop.

    memory : how the network's state spans the run.

        ``"window"`` (default): every frame the network runs over the last ``history`` frames
        (``model.config.history``, the length of the sequences it was trained on) from the zero
        state, and its prediction after the newest one is the command's. That is the function
        training fitted: the paper's recipe (and ``train.trainer``) scores one prediction after
        20 frames from a zero state, so after another number of frames the state is one the
        network never learned to read. Measured on the medium ConvLSTM-32 with the prior
        (``docs/training.md``): open-loop mirror error 80 nm at magnitudes 8-10 after 20 frames,
        230 nm after 48 and 1 070 after 5; carried through a closed loop, its residual grew
        to microns within ten frames of the switch. Before ``history`` frames exist the window
        is padded with the oldest frame, as the dense CNN's is (``models.history``).

        ``"stateful"``: one step per frame, the state carried from ``reset`` (the paper's
        "at each iteration a state is saved and used to process subsequent data"), for a
        network trained on whole runs with a loss at every step. The window mode costs
        ``history`` steps a frame, this one.
    """

    MEMORIES = ("window", "stateful")

    def __init__(self, model: ConvLSTMPredictor, scale_arcsec: float, name: str = "lstm", memory: str = "window",
                 **runtime) -> None:
        if memory not in self.MEMORIES:
            raise ValueError(f"memory must be one of {self.MEMORIES}, got {memory!r}")
        super().__init__(model, scale_arcsec, name, **runtime)
        self.memory = memory
        self.history = int(model.config.history)
        self.state = None
        self.buffer: torch.Tensor | None = None  # window mode: [B, T, 2, n, n], newest last

    def reset(self, context: ControlContext, batch: int) -> None:
        super().reset(context, batch)
        # window mode starts each frame's run from its own zero state; only stateful keeps one
        self.state = self.model.initial_state(batch, device=context.device) if self.memory == "stateful" else None
        self.buffer = None

    def observe(self, obs: Observation) -> None:
        """Take in a frame whose command will not be used (``sim.switch.watch``): in window mode
        only the history, without a forward pass (the commands that follow are the same bit for
        bit as after ``step``); stateful, a step, since the state must advance."""
        if self.memory == "stateful":
            self.step(obs)
            return
        with self._grad():
            self.buffer = push_history(self.buffer, self._to_maps(self._pol(obs)), self.history)

    def _step(self, frame: torch.Tensor, state: tuple) -> tuple[torch.Tensor, tuple]:
        if self._compiled is None:
            return self.model.step(frame, state)
        prediction, *state = self._compiled(frame, *full_history_state(self.model, frame, state))
        return prediction, tuple(state)

    def step(self, obs: Observation) -> torch.Tensor:
        with self._grad():
            frame = self._to_maps(self._pol(obs))
            if self.memory == "stateful":
                prediction, self.state = self._step(frame, self.state)
                return self._to_command(prediction)
            self.buffer = push_history(self.buffer, frame, self.history)
            if self._compiled is None:
                prediction = self.model(self.buffer)  # the zero state, oldest frame first
            else:
                state = self.model.initial_state(self.batch, device=frame.device)
                for t in range(self.history):
                    prediction, state = self._step(self.buffer[:, t], state)
            return self._to_command(prediction)


def controller_from_model(model: nn.Module, scale_arcsec: float, name: str | None = None, **runtime):
    """Wrap a predictor module (DenseCNN or ConvLSTMPredictor) as a controller.

    runtime : ``runtime=``, ``precision=``, ``threads=`` of the controllers (module docstring)."""
    if isinstance(model, DenseCNN):
        return DenseController(model, scale_arcsec, name or "dense", **runtime)
    if isinstance(model, ConvLSTMPredictor):
        return LSTMController(model, scale_arcsec, name or "lstm", **runtime)
    raise TypeError(f"no controller for a {type(model).__name__}")


def load_controller(checkpoint_dir_or_file: str | os.PathLike, kind: str | None = None,
                    name: str | None = None, **runtime):
    """A controller from a training directory (best.pt, else last.pt) or a checkpoint file.

    kind : 'dense' | 'lstm' to check the checkpoint holds that kind (None: any).
    name : the controller's name (default: the kind, with '-noprior' when it was trained
        without the adversarial prior).
    runtime : ``runtime=``, ``precision=``, ``threads=`` (module docstring).
    """


    path = resolve_checkpoint(checkpoint_dir_or_file)
    head = load_checkpoint(path)
    if head["kind"] == "linear":  # a linear predictor fine-tuned in closed loop (train.closed_loop)

        if kind is not None and kind != "linear":
            raise CheckpointError(f"checkpoint {path} holds a 'linear' predictor, not {kind!r}")
        return LinearPredictiveController(LinearPredictor.from_state(head["linear"]), name=name or "linear")
    model, ck = predictor_from_checkpoint(path)
    if kind is not None and ck["kind"] != kind:
        raise CheckpointError(f"checkpoint {path} holds a {ck['kind']!r} model, not {kind!r}")
    if name is None:
        prior = (ck.get("train_config") or {}).get("prior", True)
        name = ck["kind"] if prior else f"{ck['kind']}-noprior"
    return controller_from_model(model, float(ck["scale_arcsec"]), name, **runtime)


def closed_loop_parity(checkpoint_dir_or_file: str | os.PathLike, runtime: str = "openvino",
                       precision: str = "bf16", threads: int | None = 1, *, cfg=None,
                       magnitudes: tuple[float, ...] = (8.0, 16.0), sims: int = 4, seed: int = 0,
                       steps: int = 500, switch_frame: int = 100, gain: float = 0.35) -> dict:
    """Paired closed loops of a checkpoint's network in eager fp32 and in ``runtime``/``precision``.

    For each magnitude, ``sims`` simulations (Table-1 means of ``cfg``, default the ``gemini``
    preset; seeds ``seed .. seed+sims-1``, the same noise for both runs) run the POL integrator
    of ``gain`` until ``switch_frame``, then the learned controller; K Strehl is the
    long-exposure value over frames ``switch_frame .. steps-1``. Returns ``{"runtime", "precision",
    "threads", "per_magnitude": {mag: {"strehl_fp32": [..], "strehl_test": [..], "diff": [..],
    "mean_diff"}}, "max_abs_diff", "mean_diff"}`` (differences test - fp32, in Strehl units, 0..1).
    At the faint end single simulations diverge even between two fp32 engines (photon counting
    amplifies last-bit differences), so judge the paired mean per magnitude against 0.002 beside
    the same function run with an fp32 ``runtime`` (the divergence floor).
    """

    if sims < 1:
        raise ValueError(f"sims must be >= 1, got {sims!r}")
    if not 0 <= switch_frame < steps:
        raise ValueError(f"switch_frame must be in [0, steps) = [0, {steps}), got {switch_frame!r}")
    cfg = cfg or system_preset("gemini")
    system = AOSystem.cached(cfg)
    per_mag: dict[str, dict] = {}
    for mag in magnitudes:
        params = SimParams.from_config(cfg, batch=sims, seed=seed, magnitude=float(mag))
        strehl = {}
        for label, spec in (("fp32", {}), ("test", dict(runtime=runtime, precision=precision, threads=threads))):
            ctrl = load_controller(checkpoint_dir_or_file, **spec)
            ds = system.run(params, ctrl, steps=steps, burn_in=switch_frame, record_frames=[],
                            warmup=POLIntegrator(gain), switch_frame=switch_frame)
            strehl[label] = ds.strehl_k.values.astype(float)
        diff = strehl["test"] - strehl["fp32"]
        per_mag[f"{float(mag):g}"] = {"strehl_fp32": strehl["fp32"].round(6).tolist(),
                                      "strehl_test": strehl["test"].round(6).tolist(),
                                      "diff": diff.round(6).tolist(), "mean_diff": round(float(diff.mean()), 6)}
        log.info("closed-loop parity %s-%s at mag %g: K Strehl diff %s", runtime, precision, mag, diff)
    diffs = [d for m in per_mag.values() for d in m["diff"]]
    return {"runtime": runtime, "precision": precision, "threads": threads, "sims": sims, "steps": steps,
            "switch_frame": switch_frame, "seed": seed, "per_magnitude": per_mag,
            "max_abs_diff": float(max(abs(d) for d in diffs)), "mean_diff": float(sum(diffs) / len(diffs))}
