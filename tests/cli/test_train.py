"""``aoc train``: a diverged or interrupted run exits non-zero (130 and the resume command for
Ctrl-C); an existing run, another campaign on resume, a missing skip or checkpoint, or a device
the machine lacks is refused in one line, leaving the files as they were."""

from __future__ import annotations

import pytest
import torch

from aocompanion.cli import main
from aocompanion.train.checkpoint import load_checkpoint
from aocompanion.train.trainer import Trainer
from tests.helpers import Toy, file_hashes, one_line


def test_aoc_train_exits_non_zero_on_divergence(tmp_path, monkeypatch, capsys):
    from aocompanion.cli import train as commands

    monkeypatch.setattr(commands, "_datasets", lambda store, history: (Toy(nan_at=3, history=history, n_sub=16), None))
    monkeypatch.setattr("aocompanion.data.store.campaign_id", lambda store: "toy")
    monkeypatch.setattr(commands, "_mirror", lambda store, train: None)  # no system behind the toy: select on L1
    (tmp_path / "store").mkdir()
    rc = main(["train", "--model", "dense", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "run"),
               "--preset", "smoke", "--paper-skip", "--no-progress", "--precision", "fp32"])
    assert rc == 1
    assert "diverged" in one_line(capsys.readouterr().err, "train")
    assert not (tmp_path / "run" / "last.pt").exists()


def _train(c, out, *extra):
    return ["train", "--model", "dense", "--data", str(c["store"]), "--out", str(out), "--preset", "smoke",
            "--max-steps-per-epoch", "2", "--skip-from", str(c["linear"]), "--no-progress", *extra]


def test_train_into_a_directory_holding_a_run_is_refused(campaign, capsys):
    """Before: ``--model lstm --out DIR`` over a dense run replaced best.pt, last.pt and metrics.csv."""
    before = file_hashes(campaign["dense"])
    argv = _train(campaign, campaign["dense"])
    argv[argv.index("dense")] = "lstm"
    assert main(argv) == 2
    assert "already holds a training run" in one_line(capsys.readouterr().err, "train")
    assert file_hashes(campaign["dense"]) == before


def test_resume_on_another_campaign_is_refused_unless_forced(campaign, tmp_path, capsys):
    """Before: ``--resume`` on other data continued silently."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(campaign["dense"], run)
    before = file_hashes(run)
    argv = _train(campaign, run, "--resume", "--epochs", "2")
    argv[argv.index(str(campaign["store"]))] = str(campaign["other"])
    assert main(argv) == 2
    assert "--force" in one_line(capsys.readouterr().err, "train")
    assert file_hashes(run) == before
    assert main(argv + ["--force"]) == 0
    assert load_checkpoint(run / "last.pt")["epoch"] == 2


def test_the_skip_is_the_presets_and_is_recorded(campaign, tmp_path, capsys):
    """Before: ``aoc train --preset quick`` without --skip-from trained the paper-skip network."""
    argv = [a for a in _train(campaign, tmp_path / "run") if a not in ("--skip-from", str(campaign["linear"]))]
    assert main(argv) == 2
    assert "--skip-from" in one_line(capsys.readouterr().err, "train")
    ck = load_checkpoint(campaign["dense"] / "last.pt")
    assert ck["skip"]["kind"] == "linear-mmse" and len(ck["skip"]["linear_sha256"]) == 64
    assert main(argv + ["--paper-skip"]) == 0
    assert load_checkpoint(tmp_path / "run" / "last.pt")["skip"] == {"kind": "last"}


def test_ctrl_c_in_training_exits_130_with_the_resume_command(campaign, tmp_path, monkeypatch, capsys):
    """Before: a KeyboardInterrupt traceback with no hint."""
    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "fit", interrupted)
    argv = _train(campaign, tmp_path / "run")
    assert main(argv) == 130
    line = one_line(capsys.readouterr().err, "train")
    assert "interrupted" in line and line.endswith(" --resume") and str(tmp_path / "run") in line
    # started with --resume-if-present (as converge_medium.sh does): the same command resumes,
    # and adding --resume, which it excludes, would make it refused
    assert main([*argv, "--resume-if-present"]) == 130
    line = one_line(capsys.readouterr().err, "train")
    assert line.endswith(" --resume-if-present") and " --resume " not in line


def test_device_cuda_without_a_gpu_is_a_clear_error(campaign, tmp_path, capsys):
    """Before: an AssertionError from torch (train, simulate), or 'run again to resume' (dataset)."""
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert main(_train(campaign, tmp_path / "run", "--device", "cuda")) == 2
    assert "no CUDA GPU" in one_line(capsys.readouterr().err, "train")
    assert main(["dataset", "--out", str(tmp_path / "s.zarr"), "--sims", "2", "--device", "cuda"]) == 2
    assert "no CUDA GPU" in one_line(capsys.readouterr().err, "dataset")
    assert not (tmp_path / "s.zarr").exists()


def test_resume_without_a_checkpoint_is_an_error(campaign, tmp_path, capsys):
    """Before: ``--resume`` without last.pt started from scratch silently."""
    assert main(_train(campaign, tmp_path / "run", "--resume")) == 2
    assert "no run to resume" in one_line(capsys.readouterr().err, "train")
    assert not (tmp_path / "run").exists()
    assert main(_train(campaign, tmp_path / "run", "--resume-if-present")) == 0  # asked for explicitly
