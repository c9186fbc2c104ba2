"""Shipped weights (issue 12): ship, list, verify, load and install trained models through the
manifest, in a temporary ``AOC_HOME``."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.cli import main
from aocompanion.models.weights import CheckpointError, load_checkpoint, predictor_from_checkpoint
from aocompanion.zoo import shipped


class _Waves(torch.utils.data.Dataset):
    """Masked random maps: inputs [2T, 16, 16], targets [2, 16, 16] (what a trainer needs)."""

    def __init__(self, n=16, history=3, seed=0):
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(16) - 7.5
        self.mask = c[:, None] ** 2 + c[None, :] ** 2 <= 64
        self.x = torch.randn(n, 2 * history, 16, 16, generator=g) * self.mask
        self.y = torch.randn(n, 2, 16, 16, generator=g) * self.mask
        self.scale_arcsec, self.history, self.lead = 0.25, history, 2

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A smoke-size dense training run (best.pt, last.pt, metrics.csv), with the prior."""
    from aocompanion.train.trainer import TrainConfig, Trainer

    out = tmp_path_factory.mktemp("run") / "dense"
    home = tmp_path_factory.mktemp("home")
    cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=1, layers=2, history=3), discriminator=(4, 4, 4, 4),
                      epochs=1, batch_size=8, lr=1e-3, progress=False, precision="fp32", seed=1)
    torch.manual_seed(0)
    with pytest.MonkeyPatch.context() as mp:
        # outside the checkout, so the run records no code commit: shipping it must not depend
        # on whether this checkout has uncommitted changes (ship refuses a dirty one)
        mp.setenv("AOC_HOME", str(home))
        Trainer(cfg, _Waves(), _Waves(8, seed=1), out, data_info={"campaign_id": "0123456789abcdef"}).fit()
    return out


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    return tmp_path / "home"


def _linear(kind, path):
    from aocompanion.control.linear import LinearPredictor
    from aocompanion.control.noise_aware_linear import NoiseAwareLinearPredictor
    from aocompanion.control.spatiotemporal_linear import SpatioTemporalPredictor

    g = torch.Generator().manual_seed(3)
    basis = torch.linalg.qr(torch.randn(12, 5, generator=g))[0]
    lin = LinearPredictor(basis, torch.randn(5, 4, generator=g), history=4)
    if kind == "noise_aware":
        lin = NoiseAwareLinearPredictor([8.0, 12.0, 16.0], [lin, LinearPredictor(basis, torch.randn(5, 4), history=4)])
    elif kind == "spatiotemporal":
        lin = SpatioTemporalPredictor(torch.randn(2 * 4 * 9, 2, generator=g), torch.ones(4, 4, dtype=torch.bool),
                                      history=4)
    lin.save(path)
    return lin


def _flip_weight_byte(path):
    """Flip one bit in the middle of the largest tensor of a torch file (stored uncompressed),
    which ``torch.load`` alone reads without complaint."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    raw[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x01
    path.write_bytes(bytes(raw))


def _aoc(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_ship_lists_and_loads_a_network_bitwise(home, trained, capsys):
    e = shipped.ship("smoke/dense", trained, code_commit="ABCDEF1")
    f = home / "weights" / "smoke" / "dense.pt"
    assert e["file"] == "smoke/dense.pt" and f.is_file()
    assert e["sha256"] == shipped.sha256_file(f) and e["bytes"] == f.stat().st_size
    assert e["code_commit"] == "abcdef1" and e["prior"] is True and e["epochs"] == 1 and e["precision"] == "fp32"
    assert e["campaign"] == {"preset": None, "seed": None, "n_sims": None, "campaign_id": "0123456789abcdef"}
    original, ck = predictor_from_checkpoint(trained)
    assert e["parameters"] == sum(p.numel() for p in original.parameters())
    assert e["model_config"] == ck["model_config"] and e["skip"] == "last" and e["best_val_l1"] == ck["best_val"]
    # how the run ended, from its last.pt: its one epoch was the whole budget, so not converged
    t = e["training"]
    assert t["ended_by"] == "epochs" and t["converged"] is False and e["stopped_by"] == "epoch cap"
    assert t["samples_seen"] == 16 and t["select_on"] == "val_l1" and t["best_val_l1"] == ck["best_val"]
    assert t["recipe"]["lr"] == 1e-3 and t["recipe"]["loss"] == "l1" and t["recipe"]["batch_size"] == 8
    from aocompanion.artefacts.machine import cpu_model

    assert [r["cpu"] for r in t["sittings"]] == [cpu_model()]

    rc, out, _ = _aoc(capsys, "models", "--json")
    assert rc == 0
    listed = json.loads(out)
    assert listed["manifest"] == str(home / "weights" / "manifest.json")
    assert [m["name"] for m in listed["models"]] == ["smoke/dense"]
    assert {k: v for k, v in listed["models"][0].items() if k != "curve"} == e  # the listing adds the curve
    assert listed["models"][0]["curve"]["epoch"] == [1]
    manifest = json.loads((home / "weights" / "manifest.json").read_text())
    assert manifest["format"] == "aocompanion-weights-manifest" and manifest["version"] == 1
    rc, out, _ = _aoc(capsys, "models", "--verify")
    assert rc == 0 and "smoke/dense" in out and "verified" in out

    import aocompanion

    model = aocompanion.load_predictor("smoke/dense")
    assert not model.training
    x = torch.randn(3, 6, 16, 16, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        assert torch.equal(model(x), original(x))

    # weights only: no training state, but everything the loop reads
    data = load_checkpoint(f)
    from aocompanion.train.trainer import TRAINING_STATE_KEYS
    assert not set(TRAINING_STATE_KEYS) & data.keys()
    assert not set(TRAINING_STATE_KEYS) & set(shipped.NETWORK_KEYS)  # the two lists split a checkpoint
    assert "opt_p" in load_checkpoint(trained / "last.pt")  # the run's resume state, not shipped
    from aocompanion.control.learned import load_controller

    ctrl, ref = load_controller(f), load_controller(trained)
    assert (ctrl.name, ctrl.scale_arcsec) == (ref.name, ref.scale_arcsec)
    assert (home / "weights" / e["metrics_file"]).read_bytes() == (trained / "metrics.csv").read_bytes()


def test_a_flipped_byte_is_refused_naming_the_file(home, trained, capsys):
    shipped.ship("smoke/dense", trained)
    f = home / "weights" / "smoke" / "dense.pt"
    _flip_weight_byte(f)
    with pytest.raises(CheckpointError, match="corrupted"):  # the flip is inside the weights
        load_checkpoint(f)
    for call in (shipped.verify, shipped.load_predictor):
        with pytest.raises(shipped.ShippedWeightsError, match="damaged") as err:
            call("smoke/dense")
        assert str(f) in str(err.value) and "git checkout" in str(err.value)
        assert isinstance(err.value, CheckpointError)
    rc, out, err = _aoc(capsys, "models", "--verify")
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("aoc models: ") and str(f) in lines[0]
    f.unlink()
    with pytest.raises(shipped.ShippedWeightsError, match="missing"):
        shipped.verify("smoke/dense")


@pytest.mark.parametrize("kind", ["linear", "noise_aware", "spatiotemporal"])
def test_linear_predictors_ship_byte_for_byte_and_load_as_their_class(home, tmp_path, kind):
    src = tmp_path / f"{kind}.pt"
    lin = _linear(kind, src)
    e = shipped.ship(f"quick/{kind}", src, code_commit="0" * 40)
    assert (e["type"], e["kind"], e["install_as"]) == ("linear", kind, f"linear/{kind}.pt")
    assert (home / "weights" / e["file"]).read_bytes() == src.read_bytes()
    back = shipped.load_predictor(f"quick/{kind}")
    assert type(back) is type(lin) and torch.equal(back.weights, lin.weights)


@pytest.mark.parametrize("kind", ["linear", "noise_aware"])
def test_a_fit_for_the_plain_pseudo_inverse_installs_beside_the_loops(home, tmp_path, kind):
    """A modal predictor fitted for D+ (``fit-linear --reconstructor plain`` records it) ships
    beside the loop's fit of the same kind and installs under the kind's PLAIN_FILE, where the
    figures' registry looks for the @plain twin; the pooled one loads as a D+ controller."""
    from aocompanion.control.plain_reconstructor import PlainReconstructor
    from aocompanion.paper import controllers as registry

    regular, plain = tmp_path / f"{kind}.pt", tmp_path / f"{kind}_plain.pt"
    _linear(kind, regular)
    lin = _linear(kind, plain)
    for p in getattr(lin, "predictors", [lin]):
        p.fit_report["command_matrix"] = "plain"
    lin.save(plain)
    assert shipped.ship(f"quick/{kind}", regular, code_commit="0" * 40)["command_matrix"] == "regularised"
    e = shipped.ship(f"quick/{kind}_plain", plain, code_commit="0" * 40)
    assert (e["command_matrix"], e["install_as"]) == ("plain", f"linear/{kind}_plain.pt")
    entry = registry.entry({"linear": "linear", "noise_aware": "linear_noise_aware"}[kind])
    assert e["install_as"] == entry.plain_artefact
    installed = shipped.install("quick")
    assert installed[f"quick/{kind}_plain"].read_bytes() == plain.read_bytes()
    assert installed[f"quick/{kind}"].read_bytes() == regular.read_bytes()
    if kind == "linear":
        assert isinstance(shipped.load_controller("quick/linear_plain"), PlainReconstructor)
        assert not isinstance(shipped.load_controller("quick/linear"), PlainReconstructor)


def test_gain_scan_ships_and_loads(home, tmp_path):
    scan = xr.Dataset({"strehl_k": (("gain", "magnitude", "r0_m"), np.random.default_rng(0).random((3, 2, 1)))},
                      coords={"gain": [0.2, 0.35, 0.5], "magnitude": [8.0, 16.0], "r0_m": [0.15]},
                      attrs={"n_sims": 4, "first_seed": 1000, "steps": 50})
    scan.to_netcdf(tmp_path / "gain_scan.nc", engine="h5netcdf")
    e = shipped.ship("quick/gain_scan", tmp_path / "gain_scan.nc", code_commit="1234567")
    assert e["install_as"] == "gain_scan/gain_scan.nc" and e["scan"] == {"n_sims": 4, "first_seed": 1000, "steps": 50}
    xr.testing.assert_identical(shipped.load_predictor("quick/gain_scan"), scan)


def test_install_updates_what_it_installed_before_and_refuses_what_it_did_not(home, tmp_path):
    """A checkout that pulls newly shipped weights installs them over its earlier install (the
    install record knows those bytes), while a file changed since (a model trained here) is
    still refused."""
    def scan(seed):
        ds = xr.Dataset({"strehl_k": (("gain", "magnitude", "r0_m"), np.random.default_rng(seed).random((2, 2, 1)))},
                        coords={"gain": [0.2, 0.5], "magnitude": [8.0, 16.0], "r0_m": [0.15]},
                        attrs={"n_sims": 4, "first_seed": 1000, "steps": 50})
        ds.to_netcdf(tmp_path / f"scan{seed}.nc", engine="h5netcdf")
        return tmp_path / f"scan{seed}.nc"

    shipped.ship("quick/gain_scan", scan(1), code_commit="1234567")
    dest = shipped.install("quick")["quick/gain_scan"]
    assert dest.read_bytes() == scan(1).read_bytes()
    record = json.loads((dest.parent.parent / shipped.INSTALLED_RECORD).read_text())
    assert record == {"gain_scan/gain_scan.nc": shipped.sha256_file(dest)}
    shipped.ship("quick/gain_scan", scan(2), code_commit="1234567")  # new weights pulled
    assert shipped.install("quick")["quick/gain_scan"].read_bytes() == scan(2).read_bytes()
    dest.write_bytes(scan(3).read_bytes())  # changed here since
    with pytest.raises(FileExistsError, match="gain_scan.nc"):
        shipped.install("quick")
    assert dest.read_bytes() == scan(3).read_bytes()


def test_install_puts_files_where_the_pipeline_does_and_is_idempotent(home, trained, tmp_path):
    shipped.ship("smoke/dense", trained)
    _linear("linear", tmp_path / "linear.pt")
    shipped.ship("smoke/linear", tmp_path / "linear.pt")
    got = shipped.install("smoke")
    d = paths.model_dir("smoke", "dense")
    assert got == {"smoke/dense": d / "best.pt", "smoke/linear": paths.model_dir("smoke", "linear") / "linear.pt"}
    for name in ("best.pt", "last.pt"):
        assert (d / name).read_bytes() == (home / "weights" / "smoke" / "dense.pt").read_bytes()
    assert (d / "metrics.csv").read_bytes() == (trained / "metrics.csv").read_bytes()
    assert got["smoke/linear"].read_bytes() == (tmp_path / "linear.pt").read_bytes()
    stamps = {p: p.stat().st_mtime_ns for p in (d / "best.pt", d / "last.pt", got["smoke/linear"])}
    assert shipped.install("smoke") == got  # nothing copied again
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps

    (d / "last.pt").write_bytes(b"a model trained here")  # never overwritten silently
    with pytest.raises(FileExistsError, match="last.pt"):
        shipped.install("smoke")
    shipped.install("smoke", overwrite=True)
    assert (d / "last.pt").read_bytes() == (d / "best.pt").read_bytes()
    with pytest.raises(ValueError, match="no shipped weights"):
        shipped.install("paper")
    elsewhere = shipped.install("smoke", tmp_path / "models")
    assert elsewhere["smoke/dense"] == tmp_path / "models" / "dense" / "best.pt" and elsewhere["smoke/dense"].is_file()


def test_reshipping_replaces_the_entry_and_drops_its_stale_files(home, trained, tmp_path):
    first = shipped.ship("smoke/dense", trained)
    metrics = home / "weights" / first["metrics_file"]
    assert metrics.is_file()
    (tmp_path / "solo").mkdir()
    shutil.copy(trained / "last.pt", tmp_path / "solo" / "last.pt")  # no metrics.csv beside it
    second = shipped.ship("smoke/dense", tmp_path / "solo")
    assert "metrics_file" not in second and not metrics.exists()
    assert [m["name"] for m in shipped.list_models()] == ["smoke/dense"]
    assert shipped.verify("smoke/dense") == home / "weights" / "smoke" / "dense.pt"


def test_shipping_the_same_bits_again_keeps_the_entry(home, trained):
    first = shipped.ship("smoke/dense", trained, code_commit="ABCDEF1")
    manifest = shipped.weights_dir() / "manifest.json"
    # as if shipped on another day from another checkout
    raw = json.loads(manifest.read_text())
    raw["models"]["smoke/dense"]["shipped_at"] = "2026-01-01"
    manifest.write_text(json.dumps(raw))
    again = shipped.ship("smoke/dense", trained, code_commit="1234567")
    assert again["shipped_at"] == "2026-01-01" and again["code_commit"] == first["code_commit"]
    assert json.loads(manifest.read_text())["models"]["smoke/dense"] == again


@pytest.mark.parametrize("budget, converged", [(3.0, False), (8.0, True)])
def test_a_passes_budget_counts_as_converged_only_from_eight_passes(home, trained, tmp_path, capsys, budget,
                                                                     converged):
    """A run its passes budget ended converged only if the budget allowed CONVERGED_PASSES
    (8) passes: a smaller budget ends a run the plateau rule has not
    judged. The record carries where that rule stood, replayed from the run's scores."""
    from aocompanion.models.weights import save_checkpoint
    from aocompanion.paper.model_cards import _budget_end

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    last = load_checkpoint(run / "last.pt")
    last["ended_by"] = "passes"
    last["train_config"] = {**last["train_config"], "max_passes": budget, "patience": 5, "lr_decays": 2}
    save_checkpoint(run / "last.pt", last)
    t = shipped.ship("smoke/dense", run)["training"]
    assert t["ended_by"] == "passes" and t["converged"] is converged
    assert t["plateau_rule"] == {"lr_decays": 0, "max_lr_decays": 2, "epochs_since_improvement": 0, "patience": 5,
                                 "reached": False}
    assert _budget_end(t) == (f" (a budget of {budget:g} passes; the plateau rule had made 0 of 2 learning-rate "
                              "decays and seen 0 epochs since its last counted improvement or decay)")
    assert _budget_end({**t, "ended_by": "plateau"}) == ""
    table = _aoc(capsys, "models")[1]
    assert ("passes budget, not converged" in table) is not converged and "passes budget" in table


def test_campaign_is_read_from_the_store(home, tmp_path, trained):
    from aocompanion.data.presets import PRESETS
    from aocompanion.data.store import campaign_id, create_or_resume
    from aocompanion.sim.config import preset

    store = tmp_path / "c.zarr"
    create_or_resume(store, PRESETS["smoke"].campaign.with_overrides(seed=7), preset("gemini").to_json(),
                     np.ones((16, 16), bool))
    _linear("linear", tmp_path / "linear.pt")
    e = shipped.ship("smoke/linear", tmp_path / "linear.pt", campaign_store=store)
    assert e["campaign"] == {"preset": "smoke", "seed": 7, "n_sims": 4, "campaign_id": campaign_id(str(store))}
    with pytest.raises(ValueError, match="campaign_store"):  # the network was trained on another campaign
        shipped.ship("smoke/dense", trained, campaign_store=store)


@pytest.mark.parametrize("name", ["dense", "smoke/", "huge/dense", "smoke/dense/x", "smoke/../x", "smoke/de nse", None])
def test_bad_names_are_refused(home, trained, name):
    with pytest.raises(ValueError, match="PRESET/MODEL"):
        shipped.ship(name, trained)
    assert not (home / "weights").exists()


def test_bad_sources_and_commits_are_refused(home, trained, tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    (tmp_path / "empty").mkdir()
    for source, words in (("notes.txt", "unknown file type"), ("other.pt", "'something-else'"),
                          ("empty", "without best.pt")):
        with pytest.raises(ValueError, match=words) as err:
            shipped.ship("smoke/x", tmp_path / source)
        assert "source" in str(err.value) and "accepted" in str(err.value)
    with pytest.raises(ValueError, match="code_commit"):
        shipped.ship("smoke/dense", trained, code_commit="not-a-sha")
    bad = tmp_path / "nan"
    shutil.copytree(trained, bad)
    ck = load_checkpoint(bad / "best.pt")
    ck["model"] = {k: v * float("nan") if v.is_floating_point() else v for k, v in ck["model"].items()}
    from aocompanion.models.weights import save_checkpoint

    save_checkpoint(bad / "best.pt", {k: v for k, v in ck.items() if k not in ("format", "version", "sha256")})
    with pytest.raises(ValueError, match="non-finite"):
        shipped.ship("smoke/dense", bad)
    damaged = tmp_path / "damaged.pt"
    shutil.copy(trained / "best.pt", damaged)
    _flip_weight_byte(damaged)
    with pytest.raises((ValueError, CheckpointError), match="damaged.pt"):
        shipped.ship("smoke/dense", damaged)
    rc, _, err = _aoc(capsys, "ship", "smoke", str(trained))
    assert rc == 2 and err.startswith("aoc ship: name = 'smoke'")
    assert not (home / "weights").exists()
    with pytest.raises(KeyError, match="no weights manifest"):
        shipped.entry("smoke/dense")


def test_import_aocompanion_stays_light():
    code = "import sys, aocompanion; assert 'torch' not in sys.modules; print(callable(aocompanion.load_predictor))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_a_partial_or_damaged_medium_set_is_refused_not_replaced(home, capsys):
    """Before: a partial medium set made the headline preset quick, silently, and ``--preset
    medium`` went on to regenerate the campaign. Now: nothing shipped -> quick; the complete set
    -> medium; a part of it, or a damaged one, refused naming what is wrong (before any notebook
    runs), unless --retrain."""
    from aocompanion.paper.reproduce import headline_preset, reproduce

    assert headline_preset() == "quick"  # a home without shipped weights
    with pytest.raises(ValueError, match="no weights manifest"):
        reproduce("medium", only=["01_campaign"], progress=False)  # medium is meant to be shipped
    shutil.copytree(REPO_WEIGHTS, home / "weights")
    assert headline_preset() == "medium"
    _edit_manifest(home / "weights", lambda m: m.pop("medium/lstm"))
    for call in (lambda: headline_preset(), lambda: reproduce("auto", only=["01_campaign"], progress=False),
                 lambda: reproduce("medium", only=["01_campaign"], progress=False)):
        with pytest.raises(ValueError, match=r"incomplete or damaged.*medium/lstm missing.*--retrain"):
            call()
    assert not (home / "results" / "medium" / "notebooks" / "01_campaign.ipynb").exists()
    assert headline_preset(retrain=True) == "medium"
    (home / "weights" / "manifest.json").unlink()  # the files still there: damaged, not unshipped
    with pytest.raises(ValueError, match="no weights manifest"):
        headline_preset()
    rc, _, err = _aoc(capsys, "reproduce", "--preset", "auto", "--only", "01_campaign")
    assert rc == 2 and "no weights manifest" in err and len(err.strip().splitlines()) == 1


def test_how_training_ended_is_read_from_the_curve(tmp_path):
    from aocompanion.zoo.shipped import _training_end

    def curve(vals):
        p = tmp_path / "metrics.csv"
        p.write_text("epoch,train_l1,val_l1\n" + "".join(f"{i + 1},1.0,{v}\n" for i, v in enumerate(vals)))
        return p

    assert _training_end(curve([85.4, 87.2, 86.8, 88.4, 89.1]), 4) == {"epochs_trained": 5, "stopped_by": "early stopping"}
    assert _training_end(curve([81.0, 78.9, 78.1]), 4) == {"epochs_trained": 3, "stopped_by": "not converged"}
    assert _training_end(curve([81.0, 82.0]), None)["stopped_by"] == "not converged"  # no patience: never judged
    assert _training_end(None, 4) == {"epochs_trained": None, "stopped_by": None}


def test_a_closed_loop_fine_tune_ships_with_its_strehl_curve_and_starting_network(home, trained, tmp_path, capsys):
    """A fine-tune's best_val is a validation K Strehl: the entry says so (fine_tune) and
    claims no validation L1."""
    from aocompanion.models.weights import save_checkpoint

    ck = load_checkpoint(trained / "best.pt")
    run = tmp_path / "dense_closed_loop"
    cl_cfg = {"frames": 20, "settle_frames": 10, "epochs": 3, "lr": 3e-5}
    save_checkpoint(run / "best.pt", {**{k: ck[k] for k in ("kind", "model_config", "mask", "scale_arcsec", "history",
                                                          "lead", "model")},
                                      "train_config": {**ck["train_config"], "closed_loop": cl_cfg}, "epoch": 2,
                                      "closed_loop": {"update": 0, "rows": [], "best_val": 0.8196,
                                                      "init": str(trained)}})
    (run / "metrics.csv").write_text("epoch,updates,train_loss,train_strehl_marechal,val_strehl_k,seconds\n"
                                     "0,0,nan,nan,0.7994,0.0\n1,20,0.29,0.76,0.8125,200\n"
                                     "2,40,0.25,0.79,0.8196,190\n3,60,0.24,0.80,0.8100,185\n")
    e = shipped.ship("smoke/dense_closed_loop", run)
    assert e["best_val_l1"] is None and e["epochs_trained"] == 3 and e["stopped_by"] == "epoch budget"
    ft = e["fine_tune"]
    assert ft["val_strehl_k"] == [0.7994, 0.8125, 0.8196, 0.81] and ft["best_epoch"] == 2
    assert ft["best_val_strehl_k"] == pytest.approx(0.8196) and ft["init"] == str(trained) and ft["config"] == cl_cfg
    rc, out, _ = _aoc(capsys, "models", "--preset", "smoke")
    line = next(l for l in out.splitlines() if l.startswith("smoke/dense_closed_loop"))
    assert rc == 0 and "2/3" in line and "K Strehl 0.8196" in line and "epoch budget" in line


# --- aoc models --verify: every way a shipped set can be damaged, each exit 2 naming it --------

REPO_WEIGHTS = paths.root() / "weights"


@pytest.fixture
def medium_copy(home):
    """The repository's shipped weights (the medium set) copied into a temporary AOC_HOME."""
    shutil.copytree(REPO_WEIGHTS, home / "weights")
    return home / "weights"


def _edit_manifest(weights, edit):
    path = weights / "manifest.json"
    doc = json.loads(path.read_text())
    edit(doc["models"])
    path.write_text(json.dumps(doc))


def _verify(capsys):
    rc, out, err = _aoc(capsys, "models", "--verify")
    return rc, out, [line for line in err.splitlines() if line.startswith("aoc models: ")]


def test_verify_passes_the_shipped_set_and_says_what_it_checked(medium_copy, capsys):
    rc, out, problems = _verify(capsys)
    assert rc == 0 and not problems
    n = len(json.loads((medium_copy / "manifest.json").read_text())["models"])
    assert f"checked {n} entries" in out and "all verified" in out and "complete sets" in out


@pytest.mark.parametrize("case", ["entry removed", "manifest removed", "name of another + flipped byte",
                                  "sha256 missing", "bytes not a number", "entry a string", "extra file",
                                  "size differs"])
def test_verify_refuses_every_damage_naming_it(medium_copy, capsys, case):
    """Before: 'entry removed', 'manifest removed' and 'name of another + flipped byte' exited 0
    ('all 11 verified', 'no shipped weights', 'all 12 verified'); the malformed entries crashed
    with a KeyError / ValueError / TypeError that named no entry."""
    w = medium_copy
    if case == "entry removed":
        _edit_manifest(w, lambda m: m.pop("medium/lstm"))
        expect = ["medium/lstm missing", "lstm.pt is in"]
    elif case == "manifest removed":
        (w / "manifest.json").unlink()
        expect = ["no weights manifest"]
    elif case == "name of another + flipped byte":
        _edit_manifest(w, lambda m: m["medium/lstm"].update(name="medium/dense"))
        _flip_weight_byte(w / "medium" / "lstm.pt")
        expect = ["'medium/lstm'", "differs from its key"]
    elif case == "sha256 missing":
        _edit_manifest(w, lambda m: m["medium/linear"].pop("sha256"))
        expect = ["'medium/linear'", "sha256 = None"]
    elif case == "bytes not a number":
        _edit_manifest(w, lambda m: m["medium/linear"].update(bytes="many"))
        expect = ["'medium/linear'", "bytes = 'many'"]
    elif case == "entry a string":
        _edit_manifest(w, lambda m: m.update({"medium/linear": "linear.pt"}))
        expect = ["'medium/linear'", "is a str"]
    elif case == "extra file":
        (w / "medium" / "stray.pt").write_bytes(b"not shipped")
        expect = ["stray.pt is in", "no manifest entry names it"]
    else:
        _edit_manifest(w, lambda m: m["medium/linear"].update(bytes=m["medium/linear"]["bytes"] + 1))
        expect = ["linear.pt", "bytes, the manifest says"]
    rc, out, problems = _verify(capsys)
    assert rc == 2, (case, out, problems)
    text = "\n".join(problems)
    for piece in expect:
        assert piece in text, (case, piece, text)
    if case != "manifest removed":
        assert "problems" in out  # the summary line says it did not verify


def test_load_predictor_says_the_manifest_is_missing(medium_copy):
    (medium_copy / "manifest.json").unlink()
    with pytest.raises(shipped.UnknownWeightsError, match="no weights manifest"):
        shipped.load_predictor("medium/dense")


@pytest.mark.parametrize("field", ["code_commit", "code_commits"])
def test_a_network_trained_from_uncommitted_code_is_refused(home, trained, tmp_path, field):
    from aocompanion.models.weights import save_checkpoint

    ck = load_checkpoint(trained / "best.pt")
    ck.pop("sha256", None)
    dirty = "0123456789abcdef0123456789abcdef01234567+dirty"
    ck[field] = dirty if field == "code_commit" else ["0123456789abcdef0123456789abcdef01234567", dirty]
    save_checkpoint(tmp_path / "dirty" / "best.pt", ck)
    with pytest.raises(ValueError, match=r"source = .*uncommitted code \(code commit 0123456789ab.*\+dirty\)"):
        shipped.ship("smoke/dense", tmp_path / "dirty")
    assert not (home / "weights" / "manifest.json").exists()  # nothing written


def test_a_file_shipped_from_a_dirty_tree_needs_its_commit(home, tmp_path, monkeypatch):
    _linear("linear", tmp_path / "linear.pt")
    monkeypatch.setattr(shipped, "git_head", lambda: "0123456789abcdef0123456789abcdef01234567+dirty")
    with pytest.raises(ValueError, match="differs from its commit"):
        shipped.ship("smoke/linear", tmp_path / "linear.pt")
    assert shipped.ship("smoke/linear", tmp_path / "linear.pt", code_commit="1234567")["code_commit"] == "1234567"


def test_load_controller_by_name_builds_the_network_and_the_pooled_linear(medium_copy):
    import aocompanion

    dense = aocompanion.load_controller("medium/dense")
    assert dense.name == "dense" and hasattr(dense, "step")
    ck = load_checkpoint(medium_copy / "medium" / "dense.pt")
    assert dense.scale_arcsec == pytest.approx(float(ck["scale_arcsec"]))  # the normalisation travels with it
    assert aocompanion.load_controller("medium/linear").name == "linear"
    with pytest.raises(ValueError, match="medium/noise_aware.*needs more than its file"):
        aocompanion.load_controller("medium/noise_aware")
    with pytest.raises(shipped.UnknownWeightsError, match="no shipped weights named 'medium/nothing'"):
        aocompanion.load_controller("medium/nothing")


def test_models_json_carries_each_networks_curve_as_strict_json(medium_copy, capsys):
    import csv

    rc, out, _ = _aoc(capsys, "models", "--preset", "medium", "--json")
    assert rc == 0
    doc = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    nets = {e["name"]: e for e in doc["models"] if e["type"] == "network"}
    assert nets and all(isinstance(e.get("curve"), dict) for e in nets.values())
    with open(medium_copy / "medium" / "dense.metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    curve = nets["medium/dense"]["curve"]
    assert curve["epoch"] == [int(r["epoch"]) for r in rows]
    assert curve["val_l1"] == [float(r["val_l1"]) for r in rows]
    assert all(v is None for v in nets["medium/dense_noprior"]["curve"]["disc_loss"])  # NaN: no discriminator


def test_training_record_reads_the_shipped_entry_else_the_run_trained_here(home, trained):
    """What decision_rule asks of a network: the shipped entry's training record, else the one
    of the run aoc reproduce trained under data/PRESET/models (a quick or smoke run), else None."""
    assert shipped.training_record("smoke", "dense") is None  # neither shipped nor trained here
    local = paths.data_dir("smoke") / "models" / "dense"
    shutil.copytree(trained, local)
    rec = shipped.training_record("smoke", "dense")
    assert rec["ended_by"] == "epochs" and rec["converged"] is False  # its one-epoch cap
    shipped.ship("smoke/dense", local)
    assert shipped.training_record("smoke", "dense") == shipped.entry("smoke/dense")["training"]
