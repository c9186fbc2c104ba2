"""Adversarial trainer: learning, the prior, resume, checkpoints."""

from __future__ import annotations

import copy
import csv
import math
import os
import socket
import subprocess
import sys
import textwrap

import pytest
import torch
from torch.utils.data import Dataset

from aocompanion.artefacts import machine as machine_module
from aocompanion.sim.protocol import maps_to_slopes
from aocompanion.train.checkpoint import CheckpointError, load_checkpoint, predictor_from_checkpoint
from aocompanion.train.trainer import METRIC_COLUMNS, EpochSampler, TrainConfig, Trainer, TrainingDiverged, native_bf16
from tests.helpers import REPO, Toy, toy_trainer


class WaveSamples(Dataset):
    """Travelling plane waves on a 16x16 disc: inputs ``history`` frames, target ``lead`` ahead.

    Each sample is a sum of plane waves with fixed temporal frequencies ``omegas`` (rad per
    frame) and random wave vectors, amplitudes and phases, so the target is an exact linear
    function of each pixel's past: a learnable, deterministic stand-in for frozen flow.
    Inputs and target are masked and of order 1, like normalised slopes.
    """

    def __init__(self, n=256, history=20, lead=2, seed=0, omegas=(0.45, 1.05), n_sub=16):
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(n_sub) - (n_sub - 1) / 2
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.mask = xx**2 + yy**2 <= (n_sub / 2) ** 2
        t = torch.arange(history + lead, dtype=torch.float32).reshape(1, 1, -1, 1, 1)
        frames = torch.zeros(n, 2, history + lead, n_sub, n_sub)
        for w in omegas:
            k = torch.randn(n, 2, 2, 1, 1, 1, generator=g) * 0.6
            amp = 0.5 + torch.rand(n, 2, 1, 1, 1, generator=g)
            phase = torch.rand(n, 2, 1, 1, 1, generator=g) * 2 * math.pi
            frames += amp * torch.sin(k[:, :, 0] * xx + k[:, :, 1] * yy - w * t + phase)
        frames = (frames * self.mask).permute(0, 2, 1, 3, 4)  # [n, frames, 2, n_sub, n_sub]
        self.x = frames[:, :history].reshape(n, 2 * history, n_sub, n_sub).contiguous()
        self.y = frames[:, history - 1 + lead].contiguous()
        self.scale_arcsec, self.history, self.lead = 0.25, history, lead

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


DISC = (8, 16, 32, 64)


def _identity_l1(data) -> float:
    """L1 (per-sample sum) of 'predict the last input frame'."""
    return float((data.x[:, -2:] - data.y).abs().flatten(1).sum(1).mean())


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    yield
    torch.set_num_threads(n)


def test_dense_training_loss_falls_tenfold_with_the_prior(tmp_path):
    data = WaveSamples(256)
    cfg = TrainConfig(kind="dense", model=dict(width=8, blocks=2, layers=2), discriminator=DISC,
                      epochs=20, lr=3e-3, gamma=5.0, progress=False)
    trainer = Trainer(cfg, data, WaveSamples(64, seed=1), tmp_path)
    start = trainer.evaluate(data)
    result = trainer.fit()
    final = result.history[-1]["train_l1"]
    print(f"\ndense: train L1 {start:.1f} -> {final:.2f} ({start / final:.0f}x); "
          f"predict-last-frame {_identity_l1(data):.1f}; val {result.history[-1]['val_l1']:.2f}")
    assert final <= start / 10
    assert result.history[-1]["val_l1"] <= _identity_l1(WaveSamples(64, seed=1)) / 10


def test_lstm_training_loss_falls_tenfold(tmp_path):
    data = WaveSamples(128, history=10, omegas=(0.8,))
    cfg = TrainConfig(kind="lstm", model=dict(encoder=8, predictor=8), epochs=25, batch_size=16,
                      lr=1e-2, prior=False, progress=False)
    trainer = Trainer(cfg, data, None, tmp_path)
    start = trainer.evaluate(data)
    result = trainer.fit()
    final = result.history[-1]["train_l1"]
    print(f"\nlstm: train L1 {start:.1f} -> {final:.2f} ({start / final:.0f}x); "
          f"predict-last-frame {_identity_l1(data):.1f}")
    assert final <= start / 10
    assert math.isnan(result.history[-1]["disc_acc"])  # --no-prior: no discriminator


class NoisyMaps(Dataset):
    """Static smooth slope maps seen through white noise: every frame is the same smooth
    field (plane waves of long wavelength) plus independent Gaussian noise of std ``sigma``
    per slope, the target included. The target's noise is unpredictable, so the L1-optimal
    prediction is the smooth field alone — over-smoothed against the real (noisy) POL maps,
    as a predictor trained on faint-star data is."""

    def __init__(self, n=128, history=4, lead=2, sigma=0.5, seed=0, n_sub=16):
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(n_sub) - (n_sub - 1) / 2
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.mask = xx**2 + yy**2 <= (n_sub / 2) ** 2
        k = torch.randn(n, 2, 2, 1, 1, 1, generator=g) * 0.3
        amp = 0.5 + torch.rand(n, 2, 1, 1, 1, generator=g)
        phase = torch.rand(n, 2, 1, 1, 1, generator=g) * 2 * math.pi
        smooth = amp * torch.sin(k[:, :, 0] * xx + k[:, :, 1] * yy + phase)  # [n, 2, 1, n_sub, n_sub]
        frames = smooth + sigma * torch.randn(n, 2, history + lead, n_sub, n_sub, generator=g)
        frames = (frames * self.mask).permute(0, 2, 1, 3, 4)  # [n, frames, 2, n_sub, n_sub]
        self.x = frames[:, :history].reshape(n, 2 * history, n_sub, n_sub).contiguous()
        self.y = frames[:, history - 1 + lead].contiguous()
        self.scale_arcsec, self.history, self.lead = 0.25, history, lead

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


def _roughness(maps: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean squared difference between neighbouring valid slopes: the maps' high-frequency power."""
    dx = (maps[..., :, 1:] - maps[..., :, :-1])[..., mask[:, 1:] & mask[:, :-1]]
    dy = (maps[..., 1:, :] - maps[..., :-1, :])[..., mask[1:, :] & mask[:-1, :]]
    return float(torch.cat([dx.flatten(), dy.flatten()]).pow(2).mean())


def _smoothing_trainer(tmp_path, data, *, prior: bool, gamma: float = 5.0, epochs: int = 6, seed: int = 0,
                       batch_size: int = 16, lr: float = 3e-3) -> Trainer:
    """A small dense predictor whose skip is the mean of the input frames: it starts
    over-smoothed (half the noise std of a real map)."""
    cfg = TrainConfig(kind="dense", model=dict(width=8, blocks=2, layers=2, skip="linear"), discriminator=DISC,
                      epochs=epochs, batch_size=batch_size, lr=lr, gamma=gamma, prior=prior,
                      l1_reduction="mean", precision="fp32", progress=False, seed=seed)
    trainer = Trainer(cfg, data, None, tmp_path)
    with torch.no_grad():
        w = trainer.model.skip.weight
        w.zero_()
        for k in range(data.history):
            w[0, 2 * k] = w[1, 2 * k + 1] = 1.0 / data.history
    return trainer


def test_prior_pulls_over_smoothed_predictions_toward_the_real_maps(tmp_path):
    """What the prior is for (paper §3): D learns what real POL maps look like and the
    adversarial term pulls the predictions toward them. On ``NoisyMaps`` the predictor
    starts over-smoothed (high-frequency power 0.31 of the real maps', the newest input
    frames) and L1 alone smooths further (0.10 after 9 epochs: the target's noise is
    unpredictable). With the prior (gamma 5; L1 per slope, so that the two terms are of one
    order), from the same start and in the same sample order, the predictions get rougher,
    toward the real maps: 0.81 (0.75, 0.56, 0.72 for seeds 1–3 of this set-up; without
    the prior 0.09–0.10). Held: rougher than at the start, >= 3× the no-prior roughness,
    and closer to the real maps' (log ratio). Broken priors fail it: D's labels swapped ends
    at 0.07–0.11 (seeds 0–3), P's adversarial gradient detached equals the no-prior run, the
    adversarial term's sign flipped diverges (issue-15 mutation table). Also: D is trained
    (finite loss and accuracy every epoch). ~6 s on one thread."""
    torch.set_num_threads(1)  # the fixture restores the count; one thread: bitwise the same runs
    data, held = NoisyMaps(128), NoisyMaps(128, seed=100)
    real = _roughness(held.x[:, -2:], held.mask)
    end, start = {}, {}
    for prior in (False, True):
        trainer = _smoothing_trainer(tmp_path / f"prior{prior}", data, prior=prior, epochs=9)
        with torch.no_grad():
            start[prior] = _roughness(trainer.model(held.x), held.mask) / real
        rows = trainer.fit().history
        with torch.no_grad():
            end[prior] = _roughness(trainer.model(held.x), held.mask) / real
        if prior:
            print("\nD accuracy per epoch:", [round(r["disc_acc"], 2) for r in rows])
            assert all(0.0 <= r["disc_acc"] <= 1.0 and math.isfinite(r["disc_loss"]) for r in rows)
            assert all(math.isfinite(r["train_adv"]) for r in rows)
    print(f"roughness / real maps': start {start[True]:.3f}; end without prior {end[False]:.3f}, "
          f"with {end[True]:.3f}")
    assert start[True] == start[False] < 0.4
    assert end[False] < start[False]  # L1 alone smooths further
    assert end[True] > start[True]  # the prior pushes the other way, toward the real maps
    assert end[True] >= 3 * end[False]
    assert abs(math.log(end[True])) < abs(math.log(end[False]))  # closer to the real maps


def test_one_prior_step_moves_d_and_p_the_right_way(tmp_path):
    """The mechanics of one optimiser step of the trainer, from the same state with gamma 0
    and gamma 50. D is first trained alone (30 steps, labels written out here: real = newest
    input frame, fake = P's prediction) so that it tells them apart. Then one step: D's
    step widens the gap between its mean logits on the real maps and on the predictions it
    was shown; P's adversarial term moves P's output up the logit of the D it saw (D
    before its step), i.e. toward "real" — with gamma 0 P's step is the L1 step alone, so the
    difference between the two runs is the adversarial term's."""
    torch.set_num_threads(1)  # the fixture restores the count; one thread: bitwise the same runs
    data = NoisyMaps(32, seed=7)
    real = data.x[:, -2:]
    labels = torch.cat([torch.ones(len(real)), torch.zeros(len(real))])
    runs = {}
    for gamma in (0.0, 50.0):
        trainer = _smoothing_trainer(tmp_path / f"g{gamma}", data, prior=True, gamma=gamma, epochs=1,
                                     batch_size=32, lr=1e-2)
        with torch.no_grad():
            fake = trainer.model(data.x)
        for _ in range(30):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                trainer.disc(torch.cat([real, fake])), labels)
            trainer.opt_d.zero_grad()
            loss.backward()
            trainer.opt_d.step()
        d0, p0 = copy.deepcopy(trainer.disc), copy.deepcopy(trainer.model)
        trainer.fit()
        assert trainer.step == 1
        runs[gamma] = (trainer, d0, p0)
    trainer, d0, p0 = runs[50.0]
    with torch.no_grad():
        fake = p0(data.x)
        gap0 = float(d0(real).mean() - d0(fake).mean())
        gap1 = float(trainer.disc(real).mean() - trainer.disc(fake).mean())
        toward_real = float((d0(trainer.model(data.x)) - d0(runs[0.0][0].model(data.x))).mean())
    print(f"\nD's real-fake logit gap {gap0:.4f} -> {gap1:.4f} in its step; P's adversarial step moves "
          f"D's logit of P's output by {toward_real:+.4f}")
    assert gap0 > 0.5  # the pre-trained D tells real from fake
    assert gap1 > gap0 + 0.1
    assert toward_real > 0.1


def _disc_accuracy(trainer: Trainer, data: WaveSamples) -> float:
    """D's accuracy on held-out data: real = the newest input frame, fake = P's prediction."""
    with torch.no_grad():
        real, fake = data.x[:, -2:], trainer.model(data.x)
        logits = trainer.disc(torch.cat([real, fake]))
    labels = torch.cat([torch.ones(len(real)), torch.zeros(len(real))])
    return float(((logits > 0) == (labels > 0.5)).float().mean())


@pytest.mark.parametrize("seed", [0, 1])
def test_with_the_prior_discriminator_accuracy_moves_to_one_half(tmp_path, seed):
    """Issue 4 point 2. P starts with an offset D learns to see (D is first trained alone for
    40 steps, to >= 0.85 held-out accuracy); joint training then removes what D keys on and
    D's held-out accuracy returns to 0.5 +- 0.12 (chance on 2 x 128 held-out maps has a
    standard deviation of 0.03; measured 0.50 and 0.55 for seeds 0 and 1, 0.44 for seed 2),
    while the predictor's adversarial loss falls. On this noise-free data L1 alone would
    also remove the offset; on campaign data it does not go to 0.5 (see the issue note)."""
    data = WaveSamples(256, omegas=(0.8,), seed=seed)
    held = WaveSamples(128, omegas=(0.8,), seed=100 + seed)
    cfg = TrainConfig(kind="dense", model=dict(width=8, blocks=2, layers=2), discriminator=DISC,
                      epochs=8, lr=3e-3, gamma=5.0, progress=False, seed=seed)
    trainer = Trainer(cfg, data, None, tmp_path)
    with torch.no_grad():
        trainer.model.head.bias.fill_(0.5)  # an offset in every output map
    g = torch.Generator().manual_seed(seed)
    labels = torch.cat([torch.ones(32), torch.zeros(32)])
    for _ in range(40):
        x = data.x[torch.randint(0, len(data), (32,), generator=g)]
        with torch.no_grad():
            fake = trainer.model(x)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(
            trainer.disc(torch.cat([x[:, -2:], fake])), labels)
        trainer.opt_d.zero_grad()
        loss.backward()
        trainer.opt_d.step()
    before = _disc_accuracy(trainer, held)
    rows = trainer.fit().history
    after = _disc_accuracy(trainer, held)
    print(f"\nseed {seed}: D held-out accuracy {before:.2f} -> {after:.2f}; per epoch",
          [round(r["disc_acc"], 2) for r in rows])
    assert before >= 0.85
    assert abs(after - 0.5) <= 0.12
    assert rows[-1]["train_adv"] < rows[0]["train_adv"]


def _small_trainer(tmp_path, **kw):
    kw = {"epochs": 3, **kw}
    cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=2, layers=2), discriminator=(4, 8, 8, 8),
                      batch_size=16, lr=1e-3, progress=False, **kw)
    return Trainer(cfg, WaveSamples(72), WaveSamples(16, seed=1), tmp_path)


def _assert_same_state(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_after_kill_is_bit_identical(tmp_path, precision):
    straight = _small_trainer(tmp_path / "straight", precision=precision)
    straight.fit()
    # "kill" inside epoch 2 (72 samples = 5 steps per epoch), then resume in a new trainer
    first = _small_trainer(tmp_path / "killed", checkpoint_every=2, precision=precision)
    assert first.fit(stop_after_steps=7).stopped_early
    torch.manual_seed(1234)  # the resumed run must not depend on the process's RNG
    resumed = _small_trainer(tmp_path / "killed", precision=precision)
    resumed.fit(resume=True)
    assert resumed.step == straight.step == 15
    _assert_same_state(straight.model.state_dict(), resumed.model.state_dict())
    _assert_same_state(straight.disc.state_dict(), resumed.disc.state_dict())
    for sa, sb in zip(straight.opt_p.state_dict()["state"].values(), resumed.opt_p.state_dict()["state"].values()):
        _assert_same_state(sa, sb)
    for ra, rb in zip(straight.history_rows, resumed.history_rows):
        assert set(ra) == set(rb)
        for k in ra:
            if k not in ("seconds", "samples_per_s"):
                assert ra[k] == rb[k] or (math.isnan(ra[k]) and math.isnan(rb[k])), k
    # files
    with open(tmp_path / "killed" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3] and tuple(rows[0]) == METRIC_COLUMNS
    assert (tmp_path / "killed" / "metrics.png").stat().st_size > 1000
    ck = load_checkpoint(tmp_path / "killed" / "last.pt")
    for key in ("model", "discriminator", "opt_p", "opt_d", "epoch", "step", "rng", "sampler",
                "kind", "model_config", "mask", "scale_arcsec"):
        assert key in ck, key
    assert ck["epoch"] == 3 and ck["scale_arcsec"] == 0.25 and ck["mask"].dtype == torch.bool
    assert ck["precision"] == precision and ck["train_config"]["precision"] == precision
    assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())


@pytest.mark.slow
def test_a_compiled_run_resumes_bit_identically_and_stays_near_the_eager_one(tmp_path):
    """compile=True: the training step runs through torch.compile. Killed inside epoch 2 and
    resumed, the compiled run reaches the weights of the uninterrupted compiled run bit for bit
    (the 72-sample epochs end on a batch of 8, so the resumed process meets the two batch shapes
    in another order); it stays near the eager run (same arithmetic, other fusion: last bits,
    carried through 15 Adam steps), and a checkpoint of one setting does not resume under the
    other. fp32 throughout: under precision "auto" a CPU with bf16 units trains in bf16, where
    the two fusions round to bf16 in other places (5.7e-4 apart after 15 steps on an EPYC 26/2)."""
    torch.set_num_threads(1)  # the fixture restores the count; one thread: bitwise the same runs
    straight = _small_trainer(tmp_path / "straight", compile=True, precision="fp32")
    assert straight.step_model is not straight.model and straight.step_disc is not straight.disc
    straight.fit()
    first = _small_trainer(tmp_path / "killed", checkpoint_every=2, compile=True, precision="fp32")
    assert first.fit(stop_after_steps=7).stopped_early
    resumed = _small_trainer(tmp_path / "killed", compile=True, precision="fp32")
    resumed.fit(resume=True)
    assert resumed.step == straight.step == 15
    _assert_same_state(straight.model.state_dict(), resumed.model.state_dict())
    _assert_same_state(straight.disc.state_dict(), resumed.disc.state_dict())
    assert load_checkpoint(tmp_path / "killed" / "last.pt")["compiled"] is True

    eager = _small_trainer(tmp_path / "eager", precision="fp32")
    assert eager.step_model is eager.model
    eager.fit()
    w_c = torch.cat([p.detach().flatten() for p in straight.model.parameters()])
    w_e = torch.cat([p.detach().flatten() for p in eager.model.parameters()])
    assert float((w_c - w_e).norm() / w_e.norm()) < 1e-5  # measured 4e-8 on an EPYC 25/1: last bits, not another training
    with pytest.raises(CheckpointError, match="trained compiled.*pass --compile"):
        _small_trainer(tmp_path / "killed", precision="fp32").fit(resume=True)
    with pytest.raises(CheckpointError, match="trained eagerly.*leave out --compile"):
        _small_trainer(tmp_path / "eager", compile=True, precision="fp32").fit(resume=True)
    with pytest.raises(ValueError, match="TrainConfig.compile must be True or False"):
        TrainConfig(compile=1)


def test_a_kill_while_best_pt_is_written_loses_no_best_weights(tmp_path):
    """last.pt commits an epoch, so it is written after best.pt: killed between the two, the
    run redoes the epoch's end on resume. Written first, such a kill left a best_val in last.pt
    whose weights no best.pt held (it happened to a closed-loop run in session 7)."""
    straight = _small_trainer(tmp_path / "straight")
    rows = straight.fit().history
    best_epoch = min(rows, key=lambda r: r["val_l1"])["epoch"]  # the epoch whose best.pt is final
    killed = _small_trainer(tmp_path / "killed")
    save = killed._save

    def dies_writing_best(name):
        if name == "best.pt" and killed.epoch == best_epoch:
            raise KeyboardInterrupt
        return save(name)

    killed._save = dies_writing_best
    with pytest.raises(KeyboardInterrupt):
        killed.fit()
    _small_trainer(tmp_path / "killed").fit(resume="if-present")  # no last.pt yet if killed in epoch 1
    _assert_same_state(load_checkpoint(tmp_path / "straight" / "best.pt")["model"],
                       load_checkpoint(tmp_path / "killed" / "best.pt")["model"])


def test_best_pt_holds_the_network_without_the_training_state(tmp_path):
    """best.pt is what is shipped and run: the weights and their record, not the optimisers,
    the discriminator or the sample order, which only last.pt (the resume) needs."""
    from aocompanion.train.trainer import TRAINING_STATE_KEYS

    t = _small_trainer(tmp_path / "run", epochs=2)
    t.fit()
    best, last = load_checkpoint(tmp_path / "run" / "best.pt"), load_checkpoint(tmp_path / "run" / "last.pt")
    assert not set(TRAINING_STATE_KEYS) & set(best) and set(TRAINING_STATE_KEYS) <= set(last)
    assert last["discriminator"] is not None  # the run had the prior: its state is in last.pt only
    assert {"kind", "model_config", "mask", "scale_arcsec", "model", "best_val", "train_config", "sittings"} <= set(best)
    net, _ = predictor_from_checkpoint(tmp_path / "run")  # the directory resolves to best.pt
    assert (tmp_path / "run" / "best.pt").stat().st_size < (tmp_path / "run" / "last.pt").stat().st_size
    with pytest.raises(CheckpointError):  # nothing to resume from
        _small_trainer(tmp_path / "other", epochs=3).resume_from(tmp_path / "run" / "best.pt")


def test_bf16_runs_the_forward_passes_in_bf16_on_float32_weights(tmp_path):
    """precision='bf16': the predictor's and the discriminator's layers compute in bf16 while
    training (seen by forward hooks; the validation pass stays float32), the master weights and Adam's moments stay float32, the losses are
    finite float32 numbers, and the result differs from, but stays near, the fp32 run's."""
    seen: dict[str, set] = {"head": set(), "disc": set()}
    runs = {}
    for precision in ("fp32", "bf16"):
        t = _small_trainer(tmp_path / precision, precision=precision)
        assert t.precision == precision
        # training-mode calls only: evaluate() runs the float32 weights without autocast
        hooks = [t.model.head.register_forward_hook(
                     lambda m, i, o: m.training and seen["head"].add((precision, o.dtype))),
                 t.disc.fc.register_forward_hook(lambda m, i, o: seen["disc"].add((precision, o.dtype)))]
        t.config = TrainConfig(**{**t.config.to_dict(), "epochs": 1})
        rows = t.fit().history
        for h in hooks:
            h.remove()
        assert all(math.isfinite(rows[0][k]) for k in ("train_l1", "train_adv", "disc_loss", "val_l1"))
        runs[precision] = t
    for part in ("head", "disc"):
        assert seen[part] == {("fp32", torch.float32), ("bf16", torch.bfloat16)}, part
    bf = runs["bf16"]
    assert all(p.dtype == torch.float32 for p in [*bf.model.parameters(), *bf.disc.parameters()])
    assert all(v.dtype == torch.float32 for st in bf.opt_p.state_dict()["state"].values()
               for v in st.values() if v.is_floating_point() and v.dim() > 0)
    assert bf.model.body[0].convs[0].weight.is_contiguous(memory_format=torch.channels_last)
    w32 = torch.cat([p.detach().flatten() for p in runs["fp32"].model.parameters()])
    w16 = torch.cat([p.detach().flatten() for p in bf.model.parameters()])
    assert not torch.equal(w32, w16)
    assert float((w32 - w16).norm() / w32.norm()) < 0.05


def test_resume_refuses_another_precision_and_auto_follows_the_cpu(tmp_path, monkeypatch):
    trainer = _small_trainer(tmp_path, precision="fp32")
    trainer.config = TrainConfig(**{**trainer.config.to_dict(), "epochs": 1})
    trainer.fit()
    with pytest.raises(CheckpointError, match="precision 'fp32'.*--precision fp32"):
        _small_trainer(tmp_path, precision="bf16").fit(resume=True)
    # auto: bf16 exactly where the CPU has native bf16 (AMX-BF16 / AVX512-BF16 flags)
    assert _small_trainer(tmp_path / "a", precision="auto").precision == ("bf16" if native_bf16() else "fp32")
    monkeypatch.setattr(machine_module, "_cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    assert not native_bf16("cpu")
    auto = _small_trainer(tmp_path / "b", precision="auto")
    assert auto.precision == "fp32" and auto.memory_format == torch.contiguous_format
    if torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported():
        monkeypatch.setattr(machine_module, "_cpu_flags", lambda: frozenset({"avx512f", "amx_bf16"}))
        assert _small_trainer(tmp_path / "c", precision="auto").precision == "bf16"


def test_prior_real_target_trains_the_discriminator_on_targets_and_guards_resume(tmp_path):
    """With prior_real='target' D's real class is s* (y), not the newest input frame: on data
    whose targets differ from the inputs the two settings give different D weights, and a
    checkpoint of one does not resume under the other."""
    runs = {}
    for real in ("input", "target"):
        t = _small_trainer(tmp_path / real, prior_real=real)
        t.config = TrainConfig(**{**t.config.to_dict(), "epochs": 1})
        t.fit()
        runs[real] = t
    d_in, d_tg = runs["input"].disc.state_dict(), runs["target"].disc.state_dict()
    assert any(not torch.equal(d_in[k], d_tg[k]) for k in d_in)
    # same predictor init and the same sample order: only D's real class differs
    assert load_checkpoint(tmp_path / "target" / "last.pt")["train_config"]["prior_real"] == "target"
    with pytest.raises(CheckpointError, match="prior_real='input'"):
        _small_trainer(tmp_path / "input", prior_real="target").fit(resume=True)


def test_corrupted_checkpoint_gives_a_clear_error(tmp_path):
    trainer = _small_trainer(tmp_path)
    trainer.config = TrainConfig(**{**trainer.config.to_dict(), "epochs": 1})
    trainer.fit()
    last = tmp_path / "last.pt"
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"last\.pt is truncated or corrupted"):
        load_checkpoint(last)
    with pytest.raises(CheckpointError, match=r"last\.pt"):
        _small_trainer(tmp_path).fit(resume=True)
    other = tmp_path / "other.pt"
    torch.save({"hello": 1}, other)
    with pytest.raises(CheckpointError, match="not an aocompanion predictor checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    """Before: 'train L1 nan, best inf', exit 0 and a last.pt of NaN weights."""
    toy_trainer(tmp_path, Toy()).fit()
    good = (tmp_path / "last.pt").read_bytes()
    t = toy_trainer(tmp_path, Toy(nan_at=20), epochs=2, checkpoint_every=0)
    with pytest.raises(TrainingDiverged, match="diverged"):
        t.fit(resume=True)
    assert (tmp_path / "last.pt").read_bytes() == good  # the epoch-1 checkpoint, untouched
    # saving every step: the checkpoints of the steps before the NaN batch are written (they are
    # good), the diverged state never is
    t = toy_trainer(tmp_path, Toy(nan_at=20), epochs=2, checkpoint_every=1)
    with pytest.raises(TrainingDiverged, match="diverged"):
        t.fit(resume=True)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    assert ck["step"] < t.step + 1 and ck["epoch"] == 1


def test_epoch_sampler_is_a_function_of_seed_and_epoch():
    a = EpochSampler(50, shuffle=True, seed=3)
    a.set_epoch(4)
    b = EpochSampler(50, shuffle=True, seed=3)
    b.set_epoch(4, position=20)
    assert list(a)[20:] == list(b) and sorted(a) == list(range(50))
    shards = []
    for r in range(3):
        s = EpochSampler(50, shuffle=True, seed=3, rank=r, world=3)
        s.set_epoch(4)
        shards += list(s)
    assert set(shards) == set(range(50)) and len(shards) == 51  # padded to a multiple of 3


@pytest.mark.parametrize("kw, message", [
    (dict(kind="gru"), "TrainConfig.kind"),
    (dict(batch_size=0), "TrainConfig.batch_size"),
    (dict(lr=-1.0), "TrainConfig.lr"),
    (dict(gamma=float("nan")), "TrainConfig.gamma"),
    (dict(l1_reduction="max"), "TrainConfig.l1_reduction"),
    (dict(prior_real="noise"), "TrainConfig.prior_real"),
    (dict(precision="fp16"), r"TrainConfig.precision must be one of \('fp32', 'bf16', 'auto'\)"),
    (dict(discriminator=(8, 4)), "non-decreasing"),
])
def test_invalid_train_config(kw, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kw)


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_two_process_gloo_run_matches_rank_sharding(tmp_path, precision):
    """torchrun-like 2-process CPU run: trains, only rank 0 writes, weights agree across ranks
    (bf16: channels_last weights, buffers kept in default strides for DDP's broadcast)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(f"""
        import sys, torch
        sys.path.insert(0, {str(REPO)!r})
        from tests.train.test_trainer import WaveSamples
        from aocompanion.train.trainer import TrainConfig, Trainer
        torch.set_num_threads(1)
        cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=2, layers=2),
                          discriminator=(4, 8, 8, 8), epochs=2, batch_size=8, progress=False,
                          precision={precision!r})
        t = Trainer(cfg, WaveSamples(40), WaveSamples(8, seed=1), {str(tmp_path / 'out')!r}, device="cpu")
        t.fit()
        w = torch.cat([p.detach().flatten() for p in t.model.parameters()])
        torch.save(w, {str(tmp_path)!r} + f"/w{{t.rank}}.pt")
    """))
    procs = []
    for rank in range(2):
        env = {**os.environ, "WORLD_SIZE": "2", "RANK": str(rank), "LOCAL_RANK": str(rank),
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        procs.append(subprocess.Popen([sys.executable, str(script)], env=env))
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    assert torch.equal(torch.load(tmp_path / "w0.pt"), torch.load(tmp_path / "w1.pt"))
    ck = load_checkpoint(tmp_path / "out" / "last.pt")
    assert ck["epoch"] == 2 and ck["world_size"] == 2 and ck["step"] == 6  # ceil(40 / 2 / 8) per epoch
    assert ck["precision"] == precision


def _fit_wave_linear_predictor(data: WaveSamples, modes: int = 40):
    """A 'modal' linear predictor for WaveSamples, fitted in closed form (per-mode ridge)."""
    from aocompanion.control.linear import LinearPredictor

    mask = data.mask
    n = len(data)
    flat = maps_to_slopes(data.x.reshape(n, data.history, 2, 16, 16), mask).double()  # [n, H, S]
    target = maps_to_slopes(data.y, mask).double()
    _, _, vh = torch.linalg.svd(flat.reshape(-1, flat.shape[-1]), full_matrices=False)
    basis = vh[:modes].T
    a, b = flat @ basis, target @ basis  # [n, H, K], [n, K]
    taps = torch.stack([torch.linalg.solve(a[:, :, k].T @ a[:, :, k] + 1e-3 * torch.eye(data.history, dtype=a.dtype),
                                           a[:, :, k].T @ b[:, k]) for k in range(modes)])
    return LinearPredictor(basis, taps, history=data.history, lead=data.lead)


def test_skip_from_a_linear_predictor_starts_there_keeps_it_fixed_and_resumes(tmp_path):
    """``skip_from``: the model's skip is the linear predictor (its validation L1 before any
    step equals the linear predictor's own), the filter stays fixed while the residual network
    trains and lowers the L1 further, and the checkpoint carries the filter."""
    train, val = WaveSamples(128), WaveSamples(32, seed=1)
    lp = _fit_wave_linear_predictor(train)
    path = tmp_path / "linear.pt"
    lp.save(path)
    cfg = TrainConfig(kind="dense", model=dict(width=8, blocks=2, layers=2), discriminator=DISC, epochs=4,
                      batch_size=16, lr=1e-3, prior=False, progress=False, skip_from=str(path))
    trainer = Trainer(cfg, train, val, tmp_path / "run")
    assert trainer.model_config["skip"] == "modal" and trainer.model_config["modes"] == lp.n_modes
    start = trainer.evaluate(val)
    modes, taps = lp.map_filter(train.mask)
    pred = lp.predict(maps_to_slopes(val.x.reshape(32, 20, 2, 16, 16), train.mask))
    linear_l1 = float((pred - maps_to_slopes(val.y, train.mask)).abs().sum(1).mean())
    assert start == pytest.approx(linear_l1, rel=1e-4)
    assert linear_l1 < 0.5 * _identity_l1(val)  # the linear predictor is far better than persistence
    result = trainer.fit()
    assert result.best_val < start
    assert torch.equal(trainer.model.skip.taps, taps) and torch.equal(trainer.model.skip.modes, modes)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["train_config"]["skip_from"] == str(path) and torch.equal(ck["model"]["skip.taps"], taps)
    resumed = Trainer(cfg, train, val, tmp_path / "run")
    resumed.fit(resume=True)  # nothing left to do: same state
    _assert_same_state(trainer.model.state_dict(), resumed.model.state_dict())


def test_skip_from_errors_name_the_problem(tmp_path):
    train = WaveSamples(32)
    with pytest.raises(FileNotFoundError, match="skip_from"):
        Trainer(TrainConfig(kind="dense", model=dict(width=4, blocks=1, layers=1), discriminator=DISC,
                            progress=False, skip_from=str(tmp_path / "missing.pt")), train, None, tmp_path / "a")
    lp = _fit_wave_linear_predictor(train, modes=8)
    from aocompanion.control.linear import LinearPredictor

    short = LinearPredictor(lp.basis, lp.weights[:, -5:], history=5)
    short.save(tmp_path / "short.pt")
    with pytest.raises(ValueError, match="history 5"):
        Trainer(TrainConfig(kind="dense", model=dict(width=4, blocks=1, layers=1), discriminator=DISC,
                            progress=False, skip_from=str(tmp_path / "short.pt")), train, None, tmp_path / "b")


def test_early_stopping_on_the_validation_l1_and_after_a_resume(tmp_path, monkeypatch):
    # a scripted validation curve: best at epoch 2, then two epochs without improvement
    curve = [1.0, 0.9, 0.95, 0.92, 0.5, 0.4]

    def scripted(self):
        return {"val_l1": curve[len(self.history_rows)]}

    monkeypatch.setattr(Trainer, "validate", scripted)
    straight = _small_trainer(tmp_path / "straight", epochs=6, patience=2)
    straight.fit()
    assert [r["val_l1"] for r in straight.history_rows] == [1.0, 0.9, 0.95, 0.92]
    assert straight.epochs_since_best() == 2 and straight.stopped_early()
    assert straight.best_val == 0.9
    # killed inside epoch 3, the resumed run stops at the same epoch with the same weights
    first = _small_trainer(tmp_path / "killed", epochs=6, patience=2, checkpoint_every=2)
    assert first.fit(stop_after_steps=12).stopped_early
    resumed = _small_trainer(tmp_path / "killed", epochs=6, patience=2)
    resumed.fit(resume=True)
    assert resumed.epoch == straight.epoch == 4 and resumed.step == straight.step == 20
    _assert_same_state(straight.model.state_dict(), resumed.model.state_dict())
    # without patience the same curve trains every epoch
    full = _small_trainer(tmp_path / "full", epochs=6)
    full.fit()
    assert full.epoch == 6


def test_patience_is_validated():
    with pytest.raises(ValueError, match="TrainConfig.patience must be None or an integer >= 1"):
        TrainConfig(patience=0)


def test_overwrite_removes_the_old_runs_checkpoints_first(tmp_path):
    _small_trainer(tmp_path, epochs=1).fit()
    with pytest.raises(FileExistsError, match="--overwrite"):
        _small_trainer(tmp_path, epochs=1).fit()
    fresh = _small_trainer(tmp_path, epochs=1)
    fresh.validate = lambda: (_ for _ in ()).throw(KeyboardInterrupt)  # killed in its first epoch's end
    with pytest.raises(KeyboardInterrupt):
        fresh.fit(overwrite=True)
    assert not (tmp_path / "last.pt").exists(), "a --resume would take the replaced run's last.pt for this one"


# --- convergence: the mirror error, the plateau rule, the passes budget --------------------
def _wave_mirror(data: WaveSamples, n_act: int = 30, seed: int = 0):
    """A mirror metric for WaveSamples: a random command matrix and phase metric."""
    from aocompanion.train.mirror import MirrorMetric

    g = torch.Generator().manual_seed(seed)
    n_slopes = 2 * int(data.mask.sum())
    M = torch.randn(n_act, n_slopes, generator=g, dtype=torch.float64)
    A = torch.randn(n_act, n_act, generator=g, dtype=torch.float64)
    return MirrorMetric.from_matrices(M, A @ A.T / n_act, data.mask, data.scale_arcsec)


def test_plateau_schedule_decays_then_stops():
    from aocompanion.train.trainer import plateau_schedule

    # 0.5 % counts: 0.998 and 0.997 are not improvements on 1.0, 0.99 is
    scores = [1.0, 0.998, 0.997, 0.99, 0.989, 0.988, 0.987]
    assert plateau_schedule(scores[:3], patience=2, min_improvement=0.005, max_decays=1) == (1, 0, False)
    assert plateau_schedule(scores[:4], patience=2, min_improvement=0.005, max_decays=1) == (1, 0, False)
    assert plateau_schedule(scores[:6], patience=2, min_improvement=0.005, max_decays=1) == (1, 2, True)
    assert plateau_schedule(scores, patience=None) == (0, 0, False)  # no plateau detection
    # min_improvement 0, no decays: the old early stopping (epochs since the strict best)
    assert plateau_schedule([1.0, 0.9, 0.95, 0.92], patience=2) == (0, 2, True)


def test_a_plateau_decays_the_learning_rate_then_stops_and_resumes_bit_identically(tmp_path, monkeypatch):
    # scripted mirror error: improves, plateaus (decay), improves, plateaus (stop)
    curve = [10.0, 9.0, 8.99, 8.98, 7.0, 6.99, 6.995, 5.0]

    def scripted(self):
        return {"val_l1": 1.0, "val_mirror_nm": curve[len(self.history_rows)]}

    monkeypatch.setattr(Trainer, "validate", scripted)
    data = WaveSamples(72)
    kw = dict(epochs=8, patience=2, lr_decays=1, lr_decay_factor=0.1, min_improvement=0.005)

    def trainer(out, **extra):
        cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=2, layers=2), discriminator=(4, 8, 8, 8),
                          batch_size=16, lr=1e-3, progress=False, **kw, **extra)
        return Trainer(cfg, data, WaveSamples(16, seed=1), out, mirror=_wave_mirror(data))

    straight = trainer(tmp_path / "straight")
    result = straight.fit()
    assert result.ended_by == "plateau" and straight.select_on == "val_mirror_nm"
    assert [r["lr"] for r in straight.history_rows] == pytest.approx([1e-3] * 4 + [1e-4] * 3)
    assert straight.opt_p.param_groups[0]["lr"] == pytest.approx(1e-4)
    assert straight.best_val == 6.99 and len(straight.history_rows) == 7
    assert [r["samples_seen"] for r in straight.history_rows] == [72 * k for k in range(1, 8)]
    ck = load_checkpoint(tmp_path / "straight" / "last.pt")
    assert ck["ended_by"] == "plateau" and ck["samples_seen"] == 7 * 72 and ck["select_on"] == "val_mirror_nm"
    # killed inside epoch 6 (after the decay), the resumed run decays and stops identically
    killed = trainer(tmp_path / "killed", checkpoint_every=3)
    assert killed.fit(stop_after_steps=27).stopped_early
    resumed = trainer(tmp_path / "killed")
    assert resumed.fit(resume=True).ended_by == "plateau"
    _assert_same_state(straight.model.state_dict(), resumed.model.state_dict())
    for sa, sb in zip(straight.opt_p.state_dict()["state"].values(), resumed.opt_p.state_dict()["state"].values()):
        _assert_same_state(sa, sb)
    with open(tmp_path / "killed" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3] * 4 + [1e-4] * 3)


def test_a_passes_budget_ends_training_counted_in_samples(tmp_path):
    t = _small_trainer(tmp_path, epochs=50, max_passes=2.5, max_steps_per_epoch=2)  # 32 of 72 samples an epoch
    result = t.fit()
    assert result.ended_by == "passes"
    assert t.samples_seen == 6 * 32 and t.passes() >= 2.5 > 5 * 32 / 72
    assert _small_trainer(tmp_path / "b", epochs=2).fit().ended_by == "epochs"


def test_modal_mse_training_lowers_the_mirror_error_and_is_selected_on_it(tmp_path):
    train, val = WaveSamples(256), WaveSamples(48, seed=1)
    mirror = _wave_mirror(train)
    cfg = TrainConfig(kind="dense", model=dict(width=8, blocks=2, layers=2), discriminator=DISC, epochs=4,
                      batch_size=16, lr=2e-3, prior=False, progress=False, loss="modal-mse", val_samples=32)
    trainer = Trainer(cfg, train, val, tmp_path, mirror=mirror)
    start = trainer.validate()
    trainer.fit()
    rows = trainer.history_rows
    assert rows[-1]["val_mirror_nm"] < 0.5 * start["val_mirror_nm"]
    assert trainer.best_val == min(r["val_mirror_nm"] for r in rows)
    # the training loss is the modal MSE; the L1 is logged beside it
    assert all(math.isfinite(r["train_l1"]) and r["train_loss"] != r["train_l1"] for r in rows)
    assert len(trainer.val_subset) == 32
    with pytest.raises(CheckpointError, match="loss 'modal-mse'"):
        Trainer(TrainConfig(**{**cfg.to_dict(), "loss": "l1"}), train, val, tmp_path, mirror=mirror).fit(resume=True)
    with pytest.raises(ValueError, match="needs the system's mirror metric"):
        Trainer(cfg, train, val, tmp_path / "none")


@pytest.mark.parametrize("kw, message", [
    (dict(loss="l2"), "TrainConfig.loss"),
    (dict(lr_decay_factor=1.0), "TrainConfig.lr_decay_factor"),
    (dict(min_improvement=-0.1), "TrainConfig.min_improvement"),
    (dict(max_passes=0), "TrainConfig.max_passes"),
    (dict(val_samples=0), "TrainConfig.val_samples"),
    (dict(lr_decays=-1), "TrainConfig.lr_decays"),
])
def test_invalid_convergence_settings(kw, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kw)


def test_every_sitting_records_its_cpu_and_where_it_started(tmp_path):
    first = _small_trainer(tmp_path, checkpoint_every=2)
    first.fit(stop_after_steps=7)
    resumed = _small_trainer(tmp_path)
    resumed.fit(resume=True)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert [s["samples_seen"] for s in ck["sittings"]] == [0, 7 * 16 - 8]  # epoch 1 ends on a batch of 8
    assert all(s["cpu"] == machine_module.cpu_model() and s["threads"] >= 1 for s in ck["sittings"])
