"""Campaign store integrity: damaged chunks are found, named and rewritten; one writer
at a time; a quiet Ctrl-C; stores written before chunk hashes.

Damage is done to the files themselves, as a disk, a copy or a person would: 8 bytes flipped in
the middle of a chunk file, a chunk file truncated, a chunk file deleted. The stand-in simulator
keeps every test to seconds (the real one goes through the same ``write_chunk``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

import aocompanion.data.generate as gen
from aocompanion.cli import main
from aocompanion.data.campaign import Campaign
from aocompanion.data.generate import RandomWalkSimulator, generate
from aocompanion.data.samples import SPLITS, TrainingSamples
from aocompanion.data.store import CHUNK_ARRAYS, FLAG, StoreError, open_store, write_chunk
from aocompanion.sim.config import preset
from tests.helpers import REPO

# chunk k holds simulations 3k .. 3k+2 (chunk 3: simulation 9 alone)
CAMPAIGN = Campaign(n_sims=10, seed=11, sims_per_chunk=3, steps=200, burn_in=40, n_windows=3, window_frames=40)
CFG = preset("gemini")
SIM = RandomWalkSimulator(lose_lock_above=14.0)
INTEGRITY = "aoc_integrity"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    generate(path, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    return path


@pytest.fixture
def store(reference, tmp_path):
    """A fresh copy of the reference store."""
    path = tmp_path / "c.zarr"
    shutil.copytree(reference, path)
    return path


def chunk_file(path: Path, name: str, k: int) -> Path:
    ndim = len(json.loads((path / name / "zarr.json").read_text())["shape"])
    return path / name / "c" / "/".join([str(k)] + ["0"] * (ndim - 1))


def flip(f: Path, n: int = 8) -> None:
    b = bytearray(f.read_bytes())
    mid = len(b) // 2
    b[mid:mid + n] = bytes(x ^ 0xFF for x in b[mid:mid + n])
    f.write_bytes(bytes(b))


def truncate(f: Path) -> None:
    f.write_bytes(f.read_bytes()[: max(1, f.stat().st_size // 3)])


def delete(f: Path) -> None:
    f.unlink()


DAMAGE = {"flipped": flip, "truncated": truncate, "deleted": delete}


def all_files(path: Path) -> dict[str, bytes]:
    return {f.relative_to(path).as_posix(): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def read_every_sample(path: Path, **kw) -> None:
    for split in SPLITS:
        ds = TrainingSamples(path, split=split, **kw)
        for i in range(len(ds)):
            ds[i]


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


# --- dataset-info --verify -----------------------------------------------------------------

@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_verify_names_the_damaged_chunk(store, damage, capsys):
    assert main(["dataset-info", "--data", str(store), "--verify"]) == 0
    out = capsys.readouterr().out
    assert "verify: 4/4 written chunks intact, 0 damaged" in out
    DAMAGE[damage](chunk_file(store, "pol_slopes", 2))
    assert main(["dataset-info", "--data", str(store), "--verify"]) == 2
    cap = capsys.readouterr()
    assert "damaged: array 'pol_slopes', chunk 2 (simulations 6-8)" in cap.out
    line = one_line(cap.err)
    assert line.startswith("aoc dataset-info: ") and str(store) in line and "chunk 2" in line
    assert main(["dataset-info", "--data", str(store), "--verify", "--json"]) == 2
    verify = json.loads(capsys.readouterr().out)["verify"]
    assert verify["ok"] is False and verify["damaged_chunks"] == [2] and verify["n_intact"] == 3
    assert [(p["array"], p["chunk"], p["sims"]) for p in verify["damaged"]] == [("pol_slopes", 2, [6, 8])]


def test_verify_names_lost_records_and_static_arrays(store, capsys):
    (store / INTEGRITY / "chunk-1" / "zarr.json").unlink()
    flip(store / "valid_mask" / "c" / "0" / "0", n=2)
    assert main(["dataset-info", "--data", str(store), "--verify", "--json"]) == 2
    verify = json.loads(capsys.readouterr().out)["verify"]
    assert verify["damaged_chunks"] == [1]
    reasons = {(p["array"], p["chunk"]): p["reason"] for p in verify["damaged"]}
    assert "integrity record is missing" in reasons[(INTEGRITY, 1)]
    assert "SHA-256 mismatch" in reasons[("valid_mask", None)]


def test_dataset_info_survives_an_unreadable_chunk(store, capsys):
    truncate(chunk_file(store, "in_lock", 1))
    assert main(["dataset-info", "--data", str(store), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["unreadable_chunks"] == [1] and info["chunk_hashes"] is True


# --- training names the chunk and stops ------------------------------------------------------

@pytest.mark.parametrize("name", ["pol_slopes", "best_fit_slopes", "in_lock"])
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_training_samples_name_the_damaged_chunk(store, name, damage):
    DAMAGE[damage](chunk_file(store, name, 2))
    with pytest.raises(StoreError) as err:
        read_every_sample(store, in_lock_only=False)
    msg = str(err.value)
    assert str(store) in msg and f"array {name!r}, chunk 2 (simulations 6-8)" in msg, msg
    assert "aoc dataset-info --verify" in msg


def test_training_stops_on_non_finite_values_written_by_the_simulator(store):
    # the simulator itself produced a NaN (the chunk's hash is intact): named, not trained on
    g = zarr.open_group(str(store), mode="r")
    sl = CAMPAIGN.chunk_slice(1)
    arrays = {name: np.asarray(g[name][sl]) for name in CHUNK_ARRAYS}
    arrays["pol_slopes"][1, 0, 5] = np.nan
    write_chunk(store, CAMPAIGN, 1, arrays)
    with pytest.raises(StoreError, match=r"'pol_slopes', chunk 1 \(simulations 3-5\): holds non-finite values "
                                         r"\(simulation 4, window 0\) exactly as they were written"):
        read_every_sample(store, in_lock_only=False)


def test_a_dataloader_over_a_damaged_store_raises_store_error(store):
    sims = TrainingSamples(store, split="train", in_lock_only=False).sims  # stores the normalisation
    flip(chunk_file(store, "best_fit_slopes", int(sims[0]) // 3))
    ds = TrainingSamples(store, split="train", in_lock_only=False)  # reads no slopes: the scale is stored
    with pytest.raises(StoreError, match="SHA-256 mismatch"):
        for _ in torch.utils.data.DataLoader(ds, batch_size=64):
            pass


# --- resume rewrites the damaged chunks, and only them --------------------------------------

@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_resume_rewrites_only_the_damaged_chunk_bit_identically(reference, store, damage):
    DAMAGE[damage](chunk_file(store, "pol_slopes", 2))
    untouched = {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in store.rglob("*")
                 if f.is_file() and "/c/2" not in f.as_posix() and "chunk-2" not in f.as_posix()
                 and f.name != "zarr.json"}
    report = generate(store, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.damaged_chunks == [2] and report.chunks_run == 1 and report.sims_run == 3
    assert all_files(store) == all_files(reference)  # every file, byte for byte
    assert {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in untouched} == untouched
    assert generate(store, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False).chunks_run == 0


def test_dataset_command_reports_the_rewrite(reference, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(gen, "AOSimulator", RandomWalkSimulator)
    path = tmp_path / "smoke.zarr"
    argv = ["dataset", "--preset", "smoke", "--out", str(path), "--workers", "0", "--no-progress", "--json"]
    assert main(argv) == 0
    first = all_files(path)
    capsys.readouterr()
    truncate(chunk_file(path, "best_fit_slopes", 1))
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["this_run"]["damaged_chunks_rewritten"] == [1] and summary["this_run"]["chunks"] == 1
    assert all_files(path) == first


# --- one writer at a time ---------------------------------------------------------------------

HOLD_LOCK = textwrap.dedent("""
    import sys
    from aocompanion.data.lock import writer_lock
    with writer_lock(sys.argv[1]):
        print("locked", flush=True)
        sys.stdin.read()
""")


def test_a_second_writer_exits_naming_the_lock_and_its_pid(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(gen, "AOSimulator", RandomWalkSimulator)
    path = tmp_path / "busy.zarr"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert holder.stdout.readline().strip() == b"locked"
        rc = main(["dataset", "--preset", "smoke", "--out", str(path), "--workers", "0", "--no-progress"])
        line = one_line(capsys.readouterr().err)
        assert rc == 2
        assert line.startswith(f"aoc dataset: {path.resolve()} is being written by another process "
                               f"(pid {holder.pid}")
        assert f"lock {path.resolve()}.lock" in line
        assert not path.exists()  # it computed nothing
    finally:
        holder.communicate(b"", timeout=30)
    # released: the store can now be written, and the lock goes with the writer
    assert main(["dataset", "--preset", "smoke", "--out", str(path), "--workers", "0", "--no-progress"]) == 0
    assert open_store(path).complete and not Path(f"{path}.lock").exists()


def test_a_stale_lock_is_taken_over(tmp_path, caplog):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path = tmp_path / "stale.zarr"
    lock = Path(f"{path}.lock")
    lock.write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "started": "earlier"}))
    with caplog.at_level(logging.WARNING, logger="aocompanion.data.lock"):
        report = generate(path, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.chunks_run == CAMPAIGN.n_chunks
    assert f"took over the stale lock {lock.resolve()} of pid {dead.pid}" in caplog.text
    assert not lock.exists()


# --- a quiet Ctrl-C ---------------------------------------------------------------------------

CTRL_C = textwrap.dedent("""
    import signal
    import sys
    if __name__ == "__main__":
        signal.signal(signal.SIGINT, signal.default_int_handler)  # see test_store.SIGINT_SCRIPT
        import aocompanion.data.generate as gen
        from aocompanion.cli import main
        gen.AOSimulator = lambda: gen.RandomWalkSimulator(delay_s=4.0)
        sys.exit(main(["dataset", "--preset", "smoke", "--sims", "16", "--out", sys.argv[1], "--workers", "2",
                       "--no-progress"]))
""")


def test_ctrl_c_prints_one_line(tmp_path):
    """Ctrl-C in a terminal reaches the whole process group, Dask workers included."""
    path = tmp_path / "ctrl-c.zarr"
    script = tmp_path / "ctrl_c.py"
    script.write_text(CTRL_C)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)},
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until a chunk is done: the workers are busy
            if (path / "zarr.json").exists() and open_store(path).done_chunks:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        else:
            pytest.fail("no chunk written within 120 s")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err.decode()
    line = one_line(err.decode())
    assert line == (f"aoc dataset: interrupted; to resume, run: aoc dataset --preset smoke --sims 16 --out {path} "
                    f"--workers 2 --no-progress")
    assert not open_store(path).complete


# --- argument checks before any work ----------------------------------------------------------

@pytest.mark.parametrize("args,name", [
    (["--workers", "-1"], "--workers"),
    (["--seed", "-1"], "--seed"),
    (["--sims", "0"], "--sims"),
    (["--sims-per-chunk", "0"], "--sims-per-chunk"),
    (["--device", "tpu"], "--device"),
] + ([] if torch.cuda.is_available() else [(["--device", "cuda"], "--device")]))
def test_dataset_arguments_are_checked_first(tmp_path, monkeypatch, capsys, args, name):
    monkeypatch.setattr(gen, "AOSimulator", RandomWalkSimulator)
    path = tmp_path / "never.zarr"
    assert main(["dataset", "--preset", "smoke", "--out", str(path), "--no-progress", *args]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("aoc dataset") and name in line
    assert not path.exists()


# --- stores written before chunk hashes ------------------------------------------------------

def test_old_store_is_unverifiable_then_hashed_on_resume(reference, store, capsys):
    shutil.rmtree(store / INTEGRITY)  # what a store written before this change looks like
    assert main(["dataset-info", "--data", str(store), "--verify", "--json"]) == 0
    verify = json.loads(capsys.readouterr().out)["verify"]
    assert verify["hashed"] is False and verify["unverifiable"] == [0, 1, 2, 3] and verify["ok"]
    read_every_sample(store)  # still usable for training
    truncate(chunk_file(store, "pol_slopes", 1))
    assert main(["dataset-info", "--data", str(store), "--verify", "--json"]) == 2
    verify = json.loads(capsys.readouterr().out)["verify"]
    assert verify["damaged_chunks"] == [1] and "cannot be decoded" in verify["damaged"][0]["reason"]
    capsys.readouterr()
    report = generate(store, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.damaged_chunks == [1] and report.adopted_chunks == [0, 2, 3] and report.chunks_run == 1
    assert main(["dataset-info", "--data", str(store), "--verify", "--json"]) == 0
    verify = json.loads(capsys.readouterr().out)["verify"]
    assert verify["hashed"] is True and verify["n_intact"] == 4
    # the data as an undamaged run wrote it (the root zarr.json gained the training normalisation)
    def data(path):
        return {k: v for k, v in all_files(path).items() if not k.startswith(INTEGRITY) and k != "zarr.json"}

    assert data(store) == data(reference)
    # from now on its chunks are checked like any other
    flip(chunk_file(store, "pol_slopes", 0))
    with pytest.raises(StoreError, match=r"'pol_slopes', chunk 0 \(simulations 0-2\).*SHA-256 mismatch"):
        read_every_sample(store, in_lock_only=False)


def test_old_store_with_a_deleted_chunk_names_it_at_open(store):
    shutil.rmtree(store / INTEGRITY)
    delete(chunk_file(store, "best_fit_slopes", 3))
    with pytest.raises(StoreError, match=r"'best_fit_slopes', chunk 3 \(simulation 9\): its chunk file "
                                         r"best_fit_slopes/c/3/0/0/0/0/0 is missing"):
        TrainingSamples(store, split="train")


def test_records_are_written_before_the_flag(store):
    """A chunk whose flag is set always has its record: the record is written first."""
    g = zarr.open_group(str(store), mode="r")
    for k in range(CAMPAIGN.n_chunks):
        rec = json.loads((store / INTEGRITY / f"chunk-{k}" / "zarr.json").read_text())
        assert rec["node_type"] == "group" and rec["attributes"]["aoc_chunk"] == k
        assert set(rec["attributes"]["arrays"]) == set(CHUNK_ARRAYS)
        assert g[FLAG][CAMPAIGN.chunk_slice(k)].all()
    # the integrity group is a zarr group: xarray and zarr open the store as before, quietly
    import warnings

    import xarray as xr

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert set(xr.open_zarr(store, consolidated=False).data_vars) >= {"pol_slopes", FLAG}
        assert INTEGRITY in set(zarr.open_group(str(store), mode="r", use_consolidated=False).group_keys())


def test_unreadable_done_flags_count_as_not_written_and_are_redone(reference, store):
    truncate(store / FLAG / "c" / "1")
    delete(store / FLAG / "c" / "3")
    assert open_store(store).missing_chunks == [1, 3]
    report = generate(store, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.chunks_run == 2
    assert all_files(store) == all_files(reference)


def test_chunks_zarr_does_not_store_are_recorded_as_such(tmp_path, capsys):
    """An all-fill chunk (every window out of lock: in_lock all False) has no file: not damage."""
    path = tmp_path / "faint.zarr"
    generate(path, CAMPAIGN, CFG, simulator=RandomWalkSimulator(lose_lock_above=0.0), workers=0, progress=False)
    assert not chunk_file(path, "in_lock", 0).exists()
    rec = json.loads((path / INTEGRITY / "chunk-0" / "zarr.json").read_text())["attributes"]
    assert rec["arrays"]["in_lock"]["sha256"] is None
    assert main(["dataset-info", "--data", str(path), "--verify", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["verify"]["n_intact"] == CAMPAIGN.n_chunks
    read_every_sample(path, in_lock_only=False)
