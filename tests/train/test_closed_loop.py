"""Closed-loop fine-tuning (issue 14): it moves a trained network, its checkpoints load as
controllers, and a killed run resumes bit-identically."""

from __future__ import annotations

import csv

import pytest
import torch

from aocompanion.control.learned import load_controller
from aocompanion.models import DenseCNN
from aocompanion.models.dense import DenseConfig
from aocompanion.models.weights import CheckpointError, load_checkpoint, save_checkpoint
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem
from aocompanion.train.closed_loop import ClosedLoopConfig, ClosedLoopTrainer

TINY = {"telescope.diameter_m": 2.0, "wfs.n_subapertures": 4, "dm.n_actuators": 5}


@pytest.fixture(autouse=True)
def eager_kernels(monkeypatch):
    """The validation loops run the simulator's kernels eagerly: compiling them for the tiny
    system's shapes cost most of this file's time, and fine-tuning and its resume, not the
    kernels, are the subject here (the compiled kernels have tests of their own)."""
    monkeypatch.setenv("AOC_COMPILE", "0")


@pytest.fixture(scope="module")
def tiny():
    return AOSystem(preset("gemini", TINY))


@pytest.fixture
def init(tiny, tmp_path):
    torch.manual_seed(0)
    cfg = DenseConfig(width=4, blocks=1, layers=1, history=4, n_sub=4)
    net = DenseCNN(cfg, mask=tiny.wfs.valid)
    path = tmp_path / "init" / "best.pt"
    save_checkpoint(path, {"kind": "dense", "model_config": cfg.to_dict(), "mask": tiny.wfs.valid.clone(),
                           "scale_arcsec": 0.2, "history": 4, "lead": 2, "model": net.state_dict(),
                           "train_config": {"prior": True}})
    return path


CFG = ClosedLoopConfig(frames=3, settle_frames=2, switch_frame=5, batch=2, updates_per_epoch=2, epochs=2,
                       lr=1e-3, val_sims=2, val_steps=12)


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_fine_tune_moves_the_network_and_resumes_bit_identically(tiny, init, tmp_path):
    straight = ClosedLoopTrainer(CFG, init, tmp_path / "straight", system=tiny, progress=False)
    w0 = {k: v.clone() for k, v in straight.model.state_dict().items()}
    rows = straight.fit()
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    assert any(not torch.equal(w0[k], v) for k, v in straight.model.state_dict().items())
    killed = ClosedLoopTrainer(CFG, init, tmp_path / "killed", system=tiny, progress=False)
    killed.fit(stop_after_updates=3)  # inside epoch 2
    torch.manual_seed(99)  # the resumed run must not depend on the process's generator
    resumed = ClosedLoopTrainer(CFG, init, tmp_path / "killed", system=tiny, progress=False)
    rows2 = resumed.fit(resume=True)
    _same(straight.model.state_dict(), resumed.model.state_dict())
    for ra, rb in zip(rows, rows2):
        for k in ra:
            if k != "seconds":
                assert ra[k] == rb[k] or (ra[k] != ra[k] and rb[k] != rb[k]), k  # NaN: the starting row
    with open(tmp_path / "killed" / "metrics.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [0, 1, 2]
    ctrl = load_controller(tmp_path / "killed")  # best.pt, a predictor checkpoint like any other
    assert ctrl.name == "dense"
    # best.pt: the network and the fine-tune's record without the optimiser only a resume needs
    best, last = (load_checkpoint(tmp_path / "killed" / n) for n in ("best.pt", "last.pt"))
    assert "opt_p" in last and "opt_p" not in best and best["closed_loop"]["rows"]
    with pytest.raises(CheckpointError, match="not a closed-loop training checkpoint"):
        ClosedLoopTrainer(CFG, init, tmp_path / "other", system=tiny, progress=False).resume_from(
            tmp_path / "killed" / "best.pt")


def test_a_kill_while_best_pt_is_written_loses_no_best_weights(tiny, init, tmp_path):
    """An epoch's last.pt is written after its best.pt (see the open-loop trainer's twin test)."""
    straight = ClosedLoopTrainer(CFG, init, tmp_path / "straight", system=tiny, progress=False)
    rows = straight.fit()
    best_epoch = max(rows, key=lambda r: r["val_strehl_k"])["epoch"]
    assert best_epoch >= 1, "the tiny fine-tune must improve on its start for this test to bite"
    killed = ClosedLoopTrainer(CFG, init, tmp_path / "killed", system=tiny, progress=False)
    save = killed._save

    def dies_writing_best(name):
        if name == "best.pt" and killed.epoch == best_epoch:  # the epoch whose best.pt is final
            raise KeyboardInterrupt
        return save(name)

    killed._save = dies_writing_best
    with pytest.raises(KeyboardInterrupt):
        killed.fit()
    ClosedLoopTrainer(CFG, init, tmp_path / "killed", system=tiny, progress=False).fit(resume="if-present")
    _same(load_checkpoint(tmp_path / "straight" / "best.pt")["model"],
          load_checkpoint(tmp_path / "killed" / "best.pt")["model"])


def test_resume_refuses_another_configuration_and_a_taken_directory(tiny, init, tmp_path):
    ClosedLoopTrainer(CFG, init, tmp_path / "run", system=tiny, progress=False).fit(stop_after_updates=1)
    with pytest.raises(FileExistsError, match="already holds a closed-loop run"):
        ClosedLoopTrainer(CFG, init, tmp_path / "run", system=tiny, progress=False).fit()
    other = ClosedLoopConfig(**{**CFG.__dict__, "lr": 1e-4})
    with pytest.raises(Exception, match="another closed-loop configuration"):
        ClosedLoopTrainer(other, init, tmp_path / "run", system=tiny, progress=False).fit(resume=True)


@pytest.mark.parametrize("kw, message", [(dict(frames=0), "frames must be an integer >= 1"),
                                         (dict(lr=0.0), "lr must be a finite number > 0"),
                                         (dict(val_steps=50), "val_steps = 50 must be > switch_frame")])
def test_invalid_config(kw, message):
    with pytest.raises(ValueError, match=message):
        ClosedLoopConfig(**kw)


def test_aoc_train_closed_loop_fine_tunes_and_resumes(campaign, tmp_path, capsys):
    """`aoc train --closed-loop --init` on the Gemini system with the session's smoke network."""
    from aocompanion.cli import main

    argv = ["train", "--closed-loop", "--init", str(campaign["dense"]), "--out", str(tmp_path / "cl"),
            "--frames", "2", "--settle-frames", "1", "--updates-per-epoch", "1", "--sims", "1", "--epochs", "1",
            "--val-sims", "1", "--lr", "1e-4", "--no-progress"]
    assert main(argv) == 0
    assert "validation K Strehl" in capsys.readouterr().out
    assert (tmp_path / "cl" / "best.pt").exists() and (tmp_path / "cl" / "last.pt").exists()
    assert main([*argv[:-1], "--epochs", "2", "--resume", "--no-progress"]) == 0
    with open(tmp_path / "cl" / "metrics.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [0, 1, 2]
    assert main(["train", "--closed-loop", "--out", str(tmp_path / "x")]) == 2  # no --init: a clear error
    assert "--init" in capsys.readouterr().err


@pytest.mark.parametrize("preset_name", ["smoke", "quick", "medium", "paper"])
def test_every_presets_closed_loop_settings_are_valid_cli_options(preset_name):
    """20_closed_loop_training and tools/converge_medium.sh pass the preset's fine-tune settings
    (experiments.CLOSED_LOOP_TRAINING) as aoc train options, Preset.fine_tune_options: each
    setting arrives as itself."""
    from aocompanion.cli import build_parser
    from aocompanion.paper.experiments import CLOSED_LOOP_TRAINING
    from aocompanion.paper.presets import preset

    settings = {k: v for k, v in CLOSED_LOOP_TRAINING[preset_name].items() if k != "models"}
    argv = ["train", "--closed-loop", "--init", "x", "--out", "y", *preset(preset_name).fine_tune_options]
    args = build_parser().parse_args(argv)
    assert {k: getattr(args, k) for k in settings} == settings
    ClosedLoopConfig(frames=args.frames, settle_frames=args.settle_frames, batch=args.sims,
                     updates_per_epoch=args.updates_per_epoch, epochs=args.epochs, lr=args.lr,
                     val_sims=args.val_sims, val_steps=args.val_steps, switch_frame=args.switch_frame)


def test_a_fine_tune_converged_from_1000_updates_on_32_validation_loops():
    """The fine-tune's rule (docs/training.md): >= 1 000 updates, scored on >= 32 held-out loops."""
    from aocompanion.train.closed_loop import fine_tune_converged

    assert fine_tune_converged({"updates_per_epoch": 20, "val_sims": 32}, 50)
    assert not fine_tune_converged({"updates_per_epoch": 20, "val_sims": 32}, 49)  # 980 updates
    assert not fine_tune_converged({"updates_per_epoch": 20, "val_sims": 8}, 50)  # too few loops to select on
    assert not fine_tune_converged({}, 50)


def test_the_convergence_script_fine_tunes_with_the_presets_settings(tmp_path):
    """tools/converge_medium.sh lists the runs it would start: its fine-tunes carry the medium
    preset's settings (Preset.fine_tune_options), CLOSED_LOOP_LR replacing the learning rate
    only, and a run named alone its stage's arguments."""
    import os
    import subprocess
    import sys

    from aocompanion.paper.presets import preset
    from tests.helpers import REPO

    def listed(*argv, **env):
        out = subprocess.run(["bash", str(REPO / "tools" / "converge_medium.sh"), "list", *argv], check=True,
                             capture_output=True, text=True, cwd=tmp_path,
                             env={**os.environ, "STORE": str(tmp_path), "PY": sys.executable, **env}).stdout
        return dict(line.split("|", 1) for line in out.splitlines())

    opts = " ".join(preset("medium").fine_tune_options)
    runs = listed("closed-loop")
    # by default the networks the preset fine-tunes, under their runs' names (the L1 objective is
    # the unnamed default of a shipped name)
    assert preset("medium").closed_loop["models"] == ("dense", "dense_noprior", "dense_noprior_mse")
    assert list(runs) == ["dense_l1_closed_loop", "dense_noprior_l1_closed_loop", "dense_noprior_mse_closed_loop"]
    assert list(listed("closed-loop", CLOSED_LOOP_FROM="lstm_l1")) == ["lstm_l1_closed_loop"]
    assert runs["dense_l1_closed_loop"] == f"--closed-loop --init training/medium/dense_l1 {opts}"
    assert "--epochs 50 " in opts and "--val-sims 32 " in opts
    slower = listed("closed-loop", CLOSED_LOOP_LR="3e-5")["dense_l1_closed_loop"]
    assert slower == runs["dense_l1_closed_loop"].replace("--lr 1e-05", "--lr 3e-5") != runs["dense_l1_closed_loop"]
    assert listed("lstm_l1") == {"lstm_l1": "--model lstm --loss l1 --compile"}


def test_bench_closed_loop_quick_reports_time_and_memory():
    from aocompanion.bench.closed_loop import bench_closed_loop

    out = bench_closed_loop(quick=True)
    (p,) = out["points"]
    assert p["seconds_per_update_p50"] > 0 and p["peak_rss_mib"] > 0 and p["frames"] == 4
    assert out["_meta"]["cpu_model"]


def test_a_convlstm_fine_tunes_through_its_carried_state_and_resumes_bit_identically(tiny, tmp_path):
    """The ConvLSTM's gradient also flows through the state it carries from frame to frame."""
    from aocompanion.models.convlstm import ConvLSTMPredictor, LSTMConfig

    torch.manual_seed(0)
    cfg = LSTMConfig(encoder=3, predictor=2, n_sub=4, history=4)
    net = ConvLSTMPredictor(cfg, mask=tiny.wfs.valid)
    init = tmp_path / "init_lstm" / "best.pt"
    save_checkpoint(init, {"kind": "lstm", "model_config": cfg.to_dict(), "mask": tiny.wfs.valid.clone(),
                           "scale_arcsec": 0.2, "history": 4, "lead": 2, "model": net.state_dict(),
                           "train_config": {"prior": True}})
    cfg = ClosedLoopConfig(frames=3, settle_frames=2, switch_frame=5, batch=2, updates_per_epoch=2, epochs=1,
                           lr=1e-3, val_sims=1, val_steps=8)
    straight = ClosedLoopTrainer(cfg, init, tmp_path / "straight", system=tiny, progress=False)
    w0 = {k: v.clone() for k, v in straight.model.state_dict().items()}
    straight.fit()
    moved = [k for k, v in straight.model.state_dict().items() if not torch.equal(w0[k], v)]
    assert any(k.startswith("encoder") for k in moved), moved  # the recurrent layer learns, not only the head
    killed = ClosedLoopTrainer(cfg, init, tmp_path / "killed", system=tiny, progress=False)
    killed.fit(stop_after_updates=1)
    resumed = ClosedLoopTrainer(cfg, init, tmp_path / "killed", system=tiny, progress=False)
    resumed.fit(resume=True)
    _same(straight.model.state_dict(), resumed.model.state_dict())
    assert load_controller(tmp_path / "killed").name == "lstm"


def test_the_linear_predictor_fine_tunes_its_taps_and_resumes_bit_identically(tiny, tmp_path):
    """--init a fitted linear predictor file: its taps are the parameters; the best ones come
    back as a plain linear predictor file and as a controller."""
    from aocompanion.control.linear import LinearPredictiveController, LinearPredictor, modal_basis
    from aocompanion.control.trainable_linear import TrainableLinearPredictor

    basis = modal_basis(tiny.context.command_matrix)
    weights = torch.zeros(basis.shape[1], 4)
    weights[:, -1] = 1.0  # persistence: the newest POL frame
    init = tmp_path / "linear.pt"
    LinearPredictor(basis, weights, history=4, lead=2).save(init)
    fitted = LinearPredictor.load(init)
    module = TrainableLinearPredictor(fitted)
    h = torch.randn(3, 4, fitted.n_slopes)
    assert torch.equal(module.predict(h), fitted.predict(h))  # the same arithmetic, before any update
    cfg = ClosedLoopConfig(frames=3, settle_frames=2, switch_frame=5, batch=2, updates_per_epoch=2, epochs=1,
                           lr=1e-2, val_sims=1, val_steps=8)
    straight = ClosedLoopTrainer(cfg, init, tmp_path / "straight", system=tiny, progress=False)
    straight.fit()
    assert not torch.equal(straight.model.weights.detach(), weights)
    killed = ClosedLoopTrainer(cfg, init, tmp_path / "killed", system=tiny, progress=False)
    killed.fit(stop_after_updates=1)
    resumed = ClosedLoopTrainer(cfg, init, tmp_path / "killed", system=tiny, progress=False)
    resumed.fit(resume=True)
    assert torch.equal(straight.model.weights, resumed.model.weights)
    ctrl = load_controller(tmp_path / "killed")
    assert isinstance(ctrl, LinearPredictiveController) and ctrl.name == "linear"
    best = LinearPredictor.load(tmp_path / "killed" / "linear.pt")
    assert torch.equal(best.weights, ctrl.predictor.weights)


def test_overwrite_replaces_a_run_and_never_the_init(tiny, init, tmp_path):
    run = tmp_path / "run"
    ClosedLoopTrainer(CFG, init, run, system=tiny, progress=False).fit(stop_after_updates=1)
    with pytest.raises(FileExistsError, match="--overwrite"):
        ClosedLoopTrainer(CFG, init, run, system=tiny, progress=False).fit()
    # replaced, the old last.pt is gone at once: a new run killed before its first update
    # leaves nothing a later --resume would take for its own
    fresh = ClosedLoopTrainer(CFG, init, run, system=tiny, progress=False)
    fresh.validate = lambda: (_ for _ in ()).throw(KeyboardInterrupt)  # dies in its starting validation
    with pytest.raises(KeyboardInterrupt):
        fresh.fit(overwrite=True)
    assert not (run / "last.pt").exists() and not (run / "best.pt").exists()
    with pytest.raises(ValueError, match="--init"):
        ClosedLoopTrainer(CFG, init, init.parent, system=tiny, progress=False)
