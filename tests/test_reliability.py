"""Reliability (issue 15): nothing corrupt passes silently, nothing is overwritten by accident,
no work is thrown away at the end, no silent degraded mode. One test per finding; each failed
on the code before the issue (the note on issue 15 has the before/after table)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest
import torch
from torch.utils.data import Dataset

from aocompanion.cli import main
from aocompanion.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from aocompanion.train.trainer import TrainConfig, Trainer, TrainingDiverged


class Toy(Dataset):
    """Tiny deterministic slope maps (a disc of n_sub x n_sub, ``history`` frames in); ``nan_at``: that sample is NaN."""

    def __init__(self, n=64, nan_at: int | None = None, seed=0, history=2, n_sub=8):
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(n_sub) - (n_sub - 1) / 2
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.mask = xx**2 + yy**2 <= (n_sub / 2) ** 2
        self.x = torch.randn(n, 2 * history, n_sub, n_sub, generator=g) * self.mask
        self.y = (0.5 * self.x[:, -2:] + 0.1) * self.mask
        if nan_at is not None:
            self.x[nan_at] = math.nan
        self.scale_arcsec, self.history, self.lead = 0.25, history, 2

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


def _trainer(out, data, epochs=1, **kw):
    cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=1, layers=1, history=2), discriminator=(4, 8, 8, 8),
                      epochs=epochs, batch_size=8, progress=False, precision="fp32", **kw)
    return Trainer(cfg, data, None, out, device="cpu")


def _tree(path: Path) -> dict[str, str]:
    """sha256 of every file under ``path`` (what 'left untouched' is checked against)."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _one_line(err: str, command: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"aoc {command}: "), err
    assert "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------------ 1. corruption
def test_a_checkpoint_with_flipped_bytes_is_refused(tmp_path):
    """Before: torch.load read the damaged tensor and the checkpoint loaded."""
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"kind": "dense", "model_config": {}, "mask": torch.ones(2, 2, dtype=torch.bool),
                           "scale_arcsec": 1.0, "model": {"w": torch.arange(4096, dtype=torch.float32)}})
    assert load_checkpoint(path)["sha256"]
    raw = bytearray(path.read_bytes())
    i = raw.find(torch.arange(4096, dtype=torch.float32)[1000:1002].numpy().tobytes())  # inside the tensor
    assert i > 0
    raw[i:i + 8] = b"\xff" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="does not match its sha256"):
        load_checkpoint(path)


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    """Before: 'train L1 nan, best inf', exit 0 and a last.pt of NaN weights."""
    _trainer(tmp_path, Toy()).fit()
    good = (tmp_path / "last.pt").read_bytes()
    t = _trainer(tmp_path, Toy(nan_at=20), epochs=2, checkpoint_every=0)
    with pytest.raises(TrainingDiverged, match="diverged"):
        t.fit(resume=True)
    assert (tmp_path / "last.pt").read_bytes() == good  # the epoch-1 checkpoint, untouched
    # saving every step: the checkpoints of the steps before the NaN batch are written (they are
    # good), the diverged state never is
    t = _trainer(tmp_path, Toy(nan_at=20), epochs=2, checkpoint_every=1)
    with pytest.raises(TrainingDiverged, match="diverged"):
        t.fit(resume=True)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    assert ck["step"] < t.step + 1 and ck["epoch"] == 1


def test_aoc_train_exits_non_zero_on_divergence(tmp_path, monkeypatch, capsys):
    from aocompanion.cli import train as commands

    monkeypatch.setattr(commands, "_datasets", lambda store, history: (Toy(nan_at=3, history=history, n_sub=16), None))
    monkeypatch.setattr("aocompanion.data.store.campaign_id", lambda store: "toy")
    monkeypatch.setattr(commands, "_mirror", lambda store, train: None)  # no system behind the toy: select on L1
    (tmp_path / "store").mkdir()
    rc = main(["train", "--model", "dense", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "run"),
               "--preset", "smoke", "--paper-skip", "--no-progress", "--precision", "fp32"])
    assert rc == 1
    assert "diverged" in _one_line(capsys.readouterr().err, "train")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_export_refuses_a_checkpoint_of_non_finite_weights(tmp_path, capsys):
    """Before: ``aoc export`` exported NaN weights with exit 0."""
    t = _trainer(tmp_path / "run", Toy())
    t.fit()
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    ck["model"] = {k: torch.full_like(v, math.nan) if v.is_floating_point() else v for k, v in ck["model"].items()}
    save_checkpoint(tmp_path / "nan.pt", {k: v for k, v in ck.items() if k not in ("format", "version", "sha256")})
    assert main(["export", str(tmp_path / "nan.pt"), "--out", str(tmp_path / "m.ts")]) == 2
    assert "non-finite weights" in _one_line(capsys.readouterr().err, "export")
    assert not (tmp_path / "m.ts").exists()


def test_export_does_not_replace_an_existing_out_without_overwrite(tmp_path, capsys):
    """Before: ``aoc export DIR --out model.onnx`` replaced model.onnx and model.json beside it."""
    t = _trainer(tmp_path / "run", Toy())
    t.fit()
    out = tmp_path / "m.ts"
    assert main(["export", str(tmp_path / "run"), "--out", str(out)]) == 0
    capsys.readouterr()
    before = (out.read_bytes(), out.with_suffix(".json").read_bytes())
    assert main(["export", str(tmp_path / "run"), "--out", str(out)]) == 2
    assert "--overwrite" in _one_line(capsys.readouterr().err, "export")
    assert (out.read_bytes(), out.with_suffix(".json").read_bytes()) == before
    other = tmp_path / "n.ts"
    other.with_suffix(".json").write_text("{}")  # the metadata file alone is held too
    assert main(["export", str(tmp_path / "run"), "--out", str(other)]) == 2
    assert "n.json exists" in _one_line(capsys.readouterr().err, "export") and not other.exists()
    assert main(["export", str(tmp_path / "run"), "--out", str(out), "--overwrite"]) == 0


def test_a_damaged_linear_predictor_is_refused(tmp_path):
    from aocompanion.control.linear import LinearPredictor

    basis = torch.linalg.qr(torch.randn(12, 12, dtype=torch.float64))[0][:, :4]
    lp = LinearPredictor(basis, torch.randn(4, 3, dtype=torch.float64), history=3, lead=2)
    path = tmp_path / "linear.pt"
    lp.save(path)
    assert torch.equal(LinearPredictor.load(path).weights, lp.weights)
    raw = bytearray(path.read_bytes())
    i = raw.find(lp.weights.contiguous().numpy().tobytes()[:16])
    raw[i:i + 8] = b"\x7f" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        LinearPredictor.load(path)


# ------------------------------------------------------------------ 2. overwrite
def _train(c, out, *extra):
    return ["train", "--model", "dense", "--data", str(c["store"]), "--out", str(out), "--preset", "smoke",
            "--max-steps-per-epoch", "2", "--skip-from", str(c["linear"]), "--no-progress", *extra]


def test_train_into_a_directory_holding_a_run_is_refused(campaign, capsys):
    """Before: ``--model lstm --out DIR`` over a dense run replaced best.pt, last.pt and metrics.csv."""
    before = _tree(campaign["dense"])
    argv = _train(campaign, campaign["dense"])
    argv[argv.index("dense")] = "lstm"
    assert main(argv) == 2
    assert "already holds a training run" in _one_line(capsys.readouterr().err, "train")
    assert _tree(campaign["dense"]) == before


def test_fit_linear_refuses_to_overwrite(campaign, capsys):
    before = campaign["linear"].read_bytes()
    assert main(["fit-linear", "--data", str(campaign["other"]), "--out", str(campaign["linear"])]) == 2
    assert "--overwrite" in _one_line(capsys.readouterr().err, "fit-linear")
    assert campaign["linear"].read_bytes() == before


def test_resume_on_another_campaign_is_refused_unless_forced(campaign, tmp_path, capsys):
    """Before: ``--resume`` on other data continued silently."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(campaign["dense"], run)
    before = _tree(run)
    argv = _train(campaign, run, "--resume", "--epochs", "2")
    argv[argv.index(str(campaign["store"]))] = str(campaign["other"])
    assert main(argv) == 2
    assert "--force" in _one_line(capsys.readouterr().err, "train")
    assert _tree(run) == before
    assert main(argv + ["--force"]) == 0
    assert load_checkpoint(run / "last.pt")["epoch"] == 2


def test_the_skip_is_the_presets_and_is_recorded(campaign, tmp_path, capsys):
    """Before: ``aoc train --preset quick`` without --skip-from trained the paper-skip network."""
    argv = [a for a in _train(campaign, tmp_path / "run") if a not in ("--skip-from", str(campaign["linear"]))]
    assert main(argv) == 2
    assert "--skip-from" in _one_line(capsys.readouterr().err, "train")
    ck = load_checkpoint(campaign["dense"] / "last.pt")
    assert ck["skip"]["kind"] == "linear-mmse" and len(ck["skip"]["linear_sha256"]) == 64
    assert main(argv + ["--paper-skip"]) == 0
    assert load_checkpoint(tmp_path / "run" / "last.pt")["skip"] == {"kind": "last"}


# ------------------------------------------------------------------ 3. simulate's output and ranges
@pytest.mark.parametrize("argv, word", [
    (["--wind-speed", "1e9", "10", "25"], "wind_speed_mps"),
    (["--wind-speed", "900", "10", "25"], "pixels per frame"),
    (["--L0", "1e12"], "L0_m"),
    (["--r0", "1e-9"], "r0_m"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "100000000000000000000"], "--seed"),
    (["--device", "cuda:7"], "--device"),
    (["--out", "run.txt"], "extension"),
])
def test_simulate_refuses_before_running(argv, word, tmp_path, monkeypatch, capsys):
    """Before: --wind-speed 1e9 hung, --L0 1e12 printed "strehl_k": NaN with exit 0, --r0 1e-9
    and --seed -1 ran, run.txt was written as netCDF."""
    from aocompanion.sim import loop

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(loop.AOSystem, "run", lambda *a, **k: pytest.fail("simulated before checking its input"))
    if argv[0] == "--device" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", *argv]) == 2
    assert word in _one_line(capsys.readouterr().err, "simulate")
    assert list(tmp_path.iterdir()) == []


def test_simulate_checks_its_output_directory_first(tmp_path, monkeypatch, capsys):
    from aocompanion.sim import loop

    monkeypatch.setattr(loop.AOSystem, "run", lambda *a, **k: pytest.fail("simulated before checking --out"))
    (tmp_path / "file").write_text("x")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", "--out", str(tmp_path / "file" / "run.nc")]) == 2
    assert "not a directory" in _one_line(capsys.readouterr().err, "simulate")
    (tmp_path / "run.nc").write_text("keep")
    assert main(["simulate", "--steps", "5", "--burn-in", "1", "--out", str(tmp_path / "run.nc")]) == 2
    assert "--overwrite" in _one_line(capsys.readouterr().err, "simulate")
    assert (tmp_path / "run.nc").read_text() == "keep"


def test_simulate_writes_zarr_for_zarr(tmp_path, capsys):
    import xarray as xr

    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--out", str(tmp_path / "run.zarr")]) == 0
    assert xr.open_zarr(tmp_path / "run.zarr").sizes["frame"] == 4


def test_a_non_finite_result_is_an_error_not_json_nan(tmp_path, monkeypatch, capsys):
    from aocompanion.sim import loop

    real = loop.AOSystem.run

    def nan_run(self, *a, **k):
        ds = real(self, *a, **k)
        ds["strehl_k"][:] = math.nan
        return ds

    monkeypatch.setattr(loop.AOSystem, "run", nan_run)
    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--json", "--out", str(tmp_path / "r.nc")]) == 1
    captured = capsys.readouterr()
    assert "non-finite strehl_k" in _one_line(captured.err, "simulate")
    assert captured.out == "" and not (tmp_path / "r.nc").exists()


# ------------------------------------------------------------------ 4. one line, exit codes
def test_ctrl_c_in_training_exits_130_with_the_resume_command(campaign, tmp_path, monkeypatch, capsys):
    """Before: a KeyboardInterrupt traceback with no hint."""
    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "fit", interrupted)
    argv = _train(campaign, tmp_path / "run")
    assert main(argv) == 130
    line = _one_line(capsys.readouterr().err, "train")
    assert "interrupted" in line and line.endswith(" --resume") and str(tmp_path / "run") in line


def test_device_cuda_without_a_gpu_is_a_clear_error(campaign, tmp_path, capsys):
    """Before: an AssertionError from torch (train, simulate), or 'run again to resume' (dataset)."""
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert main(_train(campaign, tmp_path / "run", "--device", "cuda")) == 2
    assert "no CUDA GPU" in _one_line(capsys.readouterr().err, "train")
    assert main(["dataset", "--out", str(tmp_path / "s.zarr"), "--sims", "2", "--device", "cuda"]) == 2
    assert "no CUDA GPU" in _one_line(capsys.readouterr().err, "dataset")
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("command", ["simulate", "dataset"])
def test_seeds_have_one_range_everywhere(command, tmp_path, capsys):
    """Before: ``--seed -1`` was accepted by simulate and refused by dataset."""
    extra = ["--out", str(tmp_path / "s.zarr")] if command == "dataset" else []
    assert main([command, "--seed", "-1", *extra]) == 2
    assert "[0, 2**62]" in _one_line(capsys.readouterr().err, command)


# ------------------------------------------------------------------ 5. no silent degraded mode
def test_resume_without_a_checkpoint_is_an_error(campaign, tmp_path, capsys):
    """Before: ``--resume`` without last.pt started from scratch silently."""
    assert main(_train(campaign, tmp_path / "run", "--resume")) == 2
    assert "no run to resume" in _one_line(capsys.readouterr().err, "train")
    assert not (tmp_path / "run").exists()
    assert main(_train(campaign, tmp_path / "run", "--resume-if-present")) == 0  # asked for explicitly


def test_experiments_refuse_missing_controllers_unless_asked(tmp_path, monkeypatch):
    """Before: a missing network, gain scan or linear predictor was skipped with a warning."""
    from aocompanion.paper import experiments

    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="gain scan"):
        experiments.preset_controllers("smoke", models=())
    with pytest.raises(FileNotFoundError, match="trained model 'dense'"):
        experiments.preset_controllers("smoke", models=("dense",), baselines=False)
    ctrls = experiments.preset_controllers("smoke", models=("dense",), missing="skip")
    assert set(ctrls) == {"integrator", "oracle", "dm-best-fit"}  # the references stay


def test_summary_only_without_results_is_an_error(tmp_path, monkeypatch, capsys):
    """Before: a header-only summary and exit 0."""
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    assert main(["reproduce", "--preset", "smoke", "--summary-only"]) == 2
    assert "no results" in _one_line(capsys.readouterr().err, "reproduce")
    assert not (tmp_path / "results" / "smoke" / "summary.md").exists()


def test_a_paper_summary_does_not_replace_the_quick_one(tmp_path, monkeypatch, capsys):
    """Before: paper's results lay at the top level with quick's, so ``--preset paper
    --summary-only`` found the quick results and wrote over results/summary.md under the header
    'preset paper'. Now paper has its own results/paper, where there are none: exit 2."""
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    top = tmp_path / "results"
    top.mkdir()
    (top / "11_strehl_vs_magnitude.nc").write_bytes(b"the quick preset's")
    (top / "summary.md").write_text("quick summary\n")
    assert main(["reproduce", "--preset", "paper", "--summary-only"]) == 2
    assert "no results" in _one_line(capsys.readouterr().err, "reproduce")
    assert (top / "summary.md").read_text() == "quick summary\n"
    from aocompanion.artefacts import paths

    assert paths.results_dir("paper", create=False) == top / "paper"
    assert paths.figures_dir("paper") == tmp_path / "figures" / "paper"


def test_json_output_of_simulate_is_strict_json(capsys):
    assert main(["simulate", "--steps", "4", "--burn-in", "1", "--json"]) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
