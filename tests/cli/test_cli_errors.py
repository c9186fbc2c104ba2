"""Every ``aoc`` command, given a missing path, a damaged file or a bad value, prints one line
naming the problem, exits non-zero and leaves existing files untouched."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from aocompanion.cli import COMMANDS, main
from tests.helpers import file_hashes, one_line


def _flip(path: Path, at: float = 0.6, n: int = 64) -> None:
    """Overwrite ``n`` bytes at the fraction ``at`` of the file (inside its payload)."""
    raw = bytearray(path.read_bytes())
    i = int(len(raw) * at)
    raw[i:i + n] = bytes((b ^ 0xFF) for b in raw[i:i + n])
    path.write_bytes(bytes(raw))


@pytest.fixture(scope="module")
def work(campaign, tmp_path_factory):
    """Inputs for the cases: good ones (copies of the session campaign), damaged ones, and an
    ordinary file where a directory is expected."""
    d = tmp_path_factory.mktemp("cli_errors")
    shutil.copytree(campaign["store"], d / "good.zarr")
    shutil.copytree(campaign["store"], d / "damaged.zarr")
    meta = next(p for p in (d / "damaged.zarr").glob("zarr.json"))
    meta.write_text("{ this is not json")
    shutil.copytree(campaign["dense"], d / "run")
    shutil.copy(campaign["linear"], d / "linear.pt")
    shutil.copy(campaign["dense"] / "last.pt", d / "damaged.pt")
    _flip(d / "damaged.pt")
    shutil.copy(campaign["linear"], d / "damaged_linear.pt")
    _flip(d / "damaged_linear.pt", at=0.7, n=16)
    shutil.copytree(campaign["dense"], d / "damaged_run")
    _flip(d / "damaged_run" / "last.pt")
    (d / "a_file").write_text("not a directory")
    (d / "exists.nc").write_text("a result that must not be replaced by accident")
    return d


TRAIN = ["train", "--model", "dense", "--preset", "smoke", "--max-steps-per-epoch", "2", "--no-progress"]

# (case id, argv with {w} for the work directory, words the one line must contain)
CASES = [
    # simulate
    ("simulate-bad-value", ["simulate", "--magnitude", "nan"], "--magnitude"),
    ("simulate-missing-dir", ["simulate", "--steps", "3", "--burn-in", "1", "--out", "{w}/a_file/run.nc"], "not a directory"),
    ("simulate-existing-out", ["simulate", "--steps", "3", "--burn-in", "1", "--out", "{w}/linear.pt"], "extension"),
    # dataset
    ("dataset-bad-value", ["dataset", "--out", "{w}/new.zarr", "--sims", "0"], "--sims"),
    ("dataset-missing-dir", ["dataset", "--out", "{w}/a_file/new.zarr", "--sims", "2", "--workers", "0"], "a_file"),
    ("dataset-damaged", ["dataset", "--out", "{w}/damaged.zarr", "--sims", "20", "--workers", "0"], "damaged.zarr"),
    # dataset-info
    ("dataset-info-missing", ["dataset-info", "--data", "{w}/nowhere.zarr"], "nowhere.zarr"),
    ("dataset-info-damaged", ["dataset-info", "--data", "{w}/damaged.zarr"], "damaged.zarr"),
    ("dataset-info-bad-value", ["dataset-info", "--data", "{w}/good.zarr", "--verify", "--bogus"], "--bogus"),
    # telemetry, evaluate (AOT files)
    ("telemetry-missing", ["telemetry", "--data", "{w}/nowhere.zarr", "--out", "{w}/new"], "nowhere.zarr"),
    ("telemetry-damaged", ["telemetry", "--data", "{w}/damaged.zarr", "--out", "{w}/new"], "damaged.zarr"),
    ("telemetry-bad-value", ["telemetry", "--data", "{w}/good.zarr", "--out", "{w}/new", "--split", "all"], "--split"),
    ("telemetry-out-under-a-file", ["telemetry", "--data", "{w}/good.zarr", "--out", "{w}/a_file/new"], "a_file"),
    ("evaluate-missing", ["evaluate", "--telemetry", "{w}/nowhere.fits", "--no-progress"], "nowhere.fits"),
    ("evaluate-not-fits", ["evaluate", "--telemetry", "{w}/a_file", "--no-progress"], "not a FITS file"),
    ("evaluate-bad-model", ["evaluate", "--telemetry", "{w}/nowhere.fits", "--models", "warp"], "--models warp"),
    ("evaluate-existing-out", ["evaluate", "--telemetry", "{w}/nowhere.fits", "--out", "{w}/exists.nc"], "--overwrite"),
    # fit-linear
    ("fit-linear-missing", ["fit-linear", "--data", "{w}/nowhere.zarr", "--out", "{w}/new.pt"], "nowhere.zarr"),
    ("fit-linear-damaged", ["fit-linear", "--data", "{w}/damaged.zarr", "--out", "{w}/new.pt"], "damaged.zarr"),
    ("fit-linear-bad-value", ["fit-linear", "--data", "{w}/good.zarr", "--out", "{w}/new.pt", "--structure", "cubic"], "--structure"),
    ("fit-linear-plain-spatiotemporal", ["fit-linear", "--data", "{w}/good.zarr", "--out", "{w}/new.pt", "--reconstructor",
                                         "plain", "--spatiotemporal", "1"], "--reconstructor plain"),
    ("fit-linear-existing-out", ["fit-linear", "--data", "{w}/good.zarr", "--out", "{w}/linear.pt"], "--overwrite"),
    # train
    ("train-missing", [*TRAIN, "--data", "{w}/nowhere.zarr", "--out", "{w}/new", "--paper-skip"], "nowhere.zarr"),
    ("train-damaged-store", [*TRAIN, "--data", "{w}/damaged.zarr", "--out", "{w}/new", "--paper-skip"], "damaged.zarr"),
    ("train-damaged-skip", [*TRAIN, "--data", "{w}/good.zarr", "--out", "{w}/new", "--skip-from", "{w}/damaged_linear.pt"], "damaged_linear.pt"),
    ("train-damaged-checkpoint", [*TRAIN, "--data", "{w}/good.zarr", "--out", "{w}/damaged_run", "--skip-from",
                                  "{w}/linear.pt", "--resume", "--epochs", "2"], "last.pt"),
    ("train-bad-value", [*TRAIN, "--data", "{w}/good.zarr", "--out", "{w}/new", "--paper-skip", "--lr", "-1"], "--lr"),
    ("train-out-under-a-file", [*TRAIN, "--data", "{w}/good.zarr", "--out", "{w}/a_file/new", "--paper-skip"], "a_file"),
    ("train-existing-out", [*TRAIN, "--data", "{w}/good.zarr", "--out", "{w}/run", "--skip-from", "{w}/linear.pt"], "--resume"),
    # export
    ("export-missing", ["export", "--checkpoint", "{w}/nowhere"], "nowhere"),
    ("export-damaged", ["export", "--checkpoint", "{w}/damaged.pt", "--out", "{w}/new.pt2"], "damaged.pt"),
    ("export-bad-value", ["export", "--checkpoint", "{w}/run", "--format", "tflite"], "--format"),
    # reproduce
    ("reproduce-bad-value", ["reproduce", "--preset", "smoke", "--only", "99_nothing"], "99_nothing"),
    ("reproduce-bad-preset", ["reproduce", "--preset", "huge"], "--preset"),
    # models, ship (shipped weights)
    ("models-bad-value", ["models", "--preset", "huge"], "--preset"),
    ("ship-missing", ["ship", "smoke/dense", "{w}/nowhere"], "nowhere"),
    ("ship-damaged", ["ship", "smoke/dense", "{w}/damaged.pt"], "damaged.pt"),
    ("ship-bad-value", ["ship", "dense", "{w}/run"], "PRESET/MODEL"),
    # headline-points
    ("headline-points-bad-value", ["headline-points", "--preset", "smoke", "--n-sims", "1"], "--n-sims"),
    ("headline-points-bad-preset", ["headline-points", "--preset", "huge"], "--preset"),
    ("headline-points-missing-dir", ["headline-points", "--preset", "smoke", "--out", "{w}/a_file/h.nc"], "a_file"),
    ("headline-points-existing-out", ["headline-points", "--preset", "smoke", "--out", "{w}/exists.nc"], "--overwrite"),
    ("headline-points-bad-extension", ["headline-points", "--preset", "smoke", "--out", "{w}/h.csv"], "extension"),
    ("headline-points-add-without-results",
     ["headline-points", "--preset", "smoke", "--out", "{w}/none.nc", "--add", "persistence"], "--add"),
    ("headline-points-add-with-n-sims",
     ["headline-points", "--preset", "smoke", "--out", "{w}/exists.nc", "--add", "persistence", "--n-sims", "5"],
     "--n-sims"),
    ("headline-points-add-with-overwrite",
     ["headline-points", "--preset", "smoke", "--out", "{w}/exists.nc", "--add", "persistence", "--overwrite"],
     "--overwrite"),
    # train: the options of the other mode, and a closed-loop window the loop delay leaves without gradient
    ("train-closed-loop-with-open-loop-options",
     ["train", "--closed-loop", "--init", "{w}/run", "--out", "{w}/new", "--gamma", "9", "--batch-size", "7",
      "--precision", "bf16", "--data", "{w}/nowhere.zarr"], "--data, --gamma, --batch-size, --precision"),
    ("train-open-loop-with-closed-loop-options",
     TRAIN + ["--data", "{w}/good.zarr", "--out", "{w}/new", "--skip-from", "{w}/linear.pt", "--frames", "7",
              "--sims", "3", "--val-steps", "150"], "--frames, --sims, --val-steps"),
    ("train-closed-loop-window-shorter-than-the-delay",
     ["train", "--closed-loop", "--init", "{w}/run", "--out", "{w}/new", "--frames", "2", "--settle-frames", "0",
      "--no-progress"], "--frames"),
    # bench
    ("bench-bad-value", ["bench", "warp"], "warp"),
    ("bench-bad-device", ["bench", "sim", "--quick", "--device", "tpu"], "--device"),
    ("bench-compile-elsewhere", ["bench", "sim", "--quick", "--compile"], "--compile is an option of aoc bench train"),
]


def test_every_command_has_cases():
    covered = {argv[0] for _, argv, _ in CASES}
    assert covered == set(COMMANDS) | {"bench"}, set(COMMANDS) | {"bench"} - covered


@pytest.mark.parametrize("argv, word", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_one_line_non_zero_and_nothing_touched(argv, word, work, campaign, capsys):
    before, before_campaign = file_hashes(work), file_hashes(campaign["dir"])
    argv = [a.replace("{w}", str(work)) for a in argv]
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    command = f"aoc {argv[0]}" + (f" {argv[1]}" if argv[0] == "bench" and argv[1] != "warp" else "")
    assert rc != 0, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{command}: "), err
    assert word in lines[0], err
    assert file_hashes(work) == before
    assert file_hashes(campaign["dir"]) == before_campaign
    assert not any((work / n).exists() for n in ("new.zarr", "new.pt", "new", "new.ts"))


@pytest.mark.parametrize("command", ["simulate", "dataset"])
def test_seeds_have_one_range_everywhere(command, tmp_path, capsys):
    """Before: ``--seed -1`` was accepted by simulate and refused by dataset."""
    extra = ["--out", str(tmp_path / "s.zarr")] if command == "dataset" else []
    assert main([command, "--seed", "-1", *extra]) == 2
    assert "[0, 2**62]" in one_line(capsys.readouterr().err, command)
