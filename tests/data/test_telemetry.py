"""AOT telemetry (data.telemetry): a campaign's simulations written as AOT files read back by
aotpy with the system described and the same slopes, and the open-loop scores of
``aoc evaluate --telemetry`` on them equal to those of the campaign's own samples."""

from __future__ import annotations

import json

import aotpy  # the test extra installs the AOT extra's aotpy
import numpy as np
import pytest
import torch
import xarray as xr

from aocompanion.cli import main
from aocompanion.control.linear import LinearPredictor, system_phase_metric
from aocompanion.data.samples import TrainingSamples
from aocompanion.data.telemetry import (
    RESIDUAL, TelemetrySamples, campaign_recordings, export_campaign, read_aot, to_aot, write_aot,
)
from aocompanion.models.weights import predictor_from_checkpoint
from aocompanion.train.open_loop import open_loop_error, telemetry_open_loop_error
from aocompanion.zoo.shipped import load_predictor


@pytest.fixture(scope="module")
def val_files(campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("aot")
    return export_campaign(campaign["store"], out, split="val")


def test_aotpy_reads_the_system_and_the_slopes_written(campaign, gemini, val_files):
    va = TrainingSamples(campaign["store"], split="val")
    assert [int(p.stem[3:]) for p in val_files] == va.sims.tolist()
    recs = campaign_recordings(campaign["store"], va.sims)
    nv, na = gemini.wfs.n_valid, gemini.dm.n_act
    for path, rec in zip(val_files, recs):
        s = aotpy.AOSystem.read_from_file(path)
        wfs = next(w for w in s.wavefront_sensors if w.uid == "wfs")
        truth = next(w for w in s.wavefront_sensors if w.uid == "best-fit")
        grid = wfs.subaperture_mask.data
        assert wfs.n_valid_subapertures == nv and (grid >= 0).sum() == nv
        np.testing.assert_array_equal(grid >= 0, gemini.wfs.valid.numpy())
        assert wfs.wavelength == pytest.approx(640e-9) and wfs.subaperture_size == 8
        assert wfs.detector.pixel_scale == pytest.approx(gemini.wfs.pixel_scale_rad)
        # measurements [t, 2, s_v] in the file's subaperture order: the project's slopes exactly
        order = grid[grid >= 0]
        meas = wfs.measurements.data
        assert wfs.measurements.unit == "arcsec" and meas.shape == (len(rec.frame_numbers), 2, nv)
        np.testing.assert_array_equal(meas[:, :, order].reshape(len(meas), -1), rec.pol_slopes)
        np.testing.assert_array_equal(truth.measurements.data[:, :, order].reshape(len(meas), -1), rec.best_fit_slopes)
        assert wfs.measurements.time.frame_numbers == rec.frame_numbers.tolist()
        dm, loop = s.wavefront_correctors[0], s.loops[0]
        assert dm.n_valid_actuators == na
        xy = np.array([[c.x, c.y] for c in dm.actuator_coordinates])
        np.testing.assert_allclose(xy, gemini.dm.positions_m.numpy()[:, ::-1])
        assert loop.framerate == 800 and loop.delay == 2 and loop.input_sensor.uid == "wfs"
        D = gemini.calibration.interaction_matrix.double().numpy()
        np.testing.assert_allclose(loop.interaction_matrix.data.transpose(1, 0, 2).reshape(2 * nv, na) / 1e9, D,
                                   rtol=1e-6, atol=1e-6 * np.abs(D).max())  # written as float32
        assert s.main_telescope.enclosing_diameter == 8.0
        assert s.main_telescope.obstruction_diameter == pytest.approx(8.0 * 0.165)
        md = {m.key: m.value for m in s.metadata}
        assert md["NGSRMAG"] == pytest.approx(rec.magnitude) and md["AOCSEED"] == rec.seed
        atm = s.atmosphere_params[0]
        assert atm.r0 == [pytest.approx(rec.r0_m)] and atm.wavelength == pytest.approx(500e-9)
        np.testing.assert_allclose(atm.layers_wind_speed.data[0], rec.wind_speed_mps)
        back = read_aot(path)
        np.testing.assert_array_equal(back.pol_slopes, rec.pol_slopes)
        np.testing.assert_array_equal(back.best_fit_slopes, rec.best_fit_slopes)
        np.testing.assert_array_equal(back.frame_numbers, rec.frame_numbers)
        assert back.magnitude == rec.magnitude and back.delay_frames == 2


def test_telemetry_samples_are_the_campaigns_samples(campaign, val_files):
    va = TrainingSamples(campaign["store"], split="val")
    ts = TelemetrySamples([read_aot(p) for p in val_files], va.scale_arcsec)
    assert len(ts) == len(va) and ts.target == "best_fit_slopes"
    for i in (0, 1, len(va) // 2, len(va) - 1):
        x, y = va[i]
        tx, ty = ts[i]
        torch.testing.assert_close(tx, x, rtol=0, atol=0)
        torch.testing.assert_close(ty, y, rtol=0, atol=0)
        assert ts.sample_index(i)[1:] == va.sample_index(i)[1:]


def test_open_loop_error_on_telemetry_equals_the_campaigns(campaign, gemini, val_files):
    va = TrainingSamples(campaign["store"], split="val")
    net, _ = predictor_from_checkpoint(campaign["dense"])
    preds = {"persistence": "persistence", "linear": LinearPredictor.load(campaign["linear"]), "dense": net}
    kw = dict(magnitude_edges=(8.0, 12.0, 16.0), n_samples=50, seed=2)
    ref = open_loop_error(va, gemini.context, system_phase_metric(gemini), preds, **kw)
    got = telemetry_open_loop_error([read_aot(p) for p in val_files], gemini, preds, scale_arcsec=va.scale_arcsec, **kw)
    np.testing.assert_array_equal(got.n_samples.values, ref.n_samples.values)
    # the same samples through the same float32 operations: nothing but rounding may differ
    np.testing.assert_allclose(got.wfe_rms_nm.values, ref.wfe_rms_nm.values, rtol=1e-6)
    assert got.attrs["target"] == "best_fit_slopes" and got.wfe_rms_nm.attrs["units"] == "nm"


def test_aoc_evaluate_telemetry_reports_the_open_loop_error(campaign, gemini, val_files, tmp_path, capsys):
    out = tmp_path / "eval.nc"
    argv = ["evaluate", "--telemetry", *map(str, val_files), "--preset", "medium", "--models", "linear",
            "--no-progress", "--json", "--out", str(out)]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    va = TrainingSamples(campaign["store"], split="val")
    ref = open_loop_error(va, gemini.context, system_phase_metric(gemini),
                          {"persistence": "persistence", "linear": load_predictor("medium/linear")}, n_samples=None)
    for p in ("persistence", "linear"):
        for b, v in zip(ref.magnitude_bin.values, ref.wfe_rms_nm.sel(predictor=p).values):
            if np.isfinite(v):
                # the campaign's samples are normalised and scaled back (float32 rounding), the file's are not
                assert got["wfe_rms_nm"][p][b] == pytest.approx(float(v), rel=1e-5)
    assert got["target"] == "best_fit_slopes" and got["n_recordings"] == len(val_files)
    ds = xr.load_dataset(out, engine="h5netcdf")
    assert ds.attrs["Conventions"].startswith("CF") and ds.wfe_rms_nm.attrs["units"] == "nm"


def test_residual_measurements_with_commands_are_read_as_pol(campaign, gemini, tmp_path):
    (rec,) = campaign_recordings(campaign["store"], [0])
    s = to_aot(gemini, rec)
    wfs, loop = s.wavefront_sensors[0], s.loops[0]
    T, na, nv, d = len(rec.frame_numbers), gemini.dm.n_act, gemini.wfs.n_valid, 2
    # commands sent at every frame (m), and the residual a sensor would then measure
    cmd = np.random.default_rng(0).normal(0, 50e-9, (T, na))
    D = loop.interaction_matrix.data.astype(np.float64)  # [s_v, 2, a_v], arcsec per m
    frames = rec.frame_numbers
    at = {int(f): i for i, f in enumerate(frames)}
    on_mirror = np.array([cmd[at[int(f) - d]] if int(f) - d in at else np.zeros(na) for f in frames])
    dc = np.einsum("sda,ta->tds", D, on_mirror)  # file order = row-major order here
    res = rec.pol_slopes.reshape(T, 2, nv) - dc
    wfs.measurements = aotpy.Image("WFS_MEASUREMENTS", res, unit="arcsec", time=wfs.measurements.time,
                                   metadata=[aotpy.Metadatum("AOCKIND", RESIDUAL)])
    loop.commands = aotpy.Image("LOOP_COMMANDS", cmd, unit="m", time=loop.time)
    path = tmp_path / "residual.fits"
    s.write_to_file(path)
    back = read_aot(path)
    keep = np.array([int(f) - d in at for f in frames])
    np.testing.assert_array_equal(back.frame_numbers, frames[keep])
    np.testing.assert_allclose(back.pol_slopes, rec.pol_slopes[keep], atol=1e-5 * np.abs(rec.pol_slopes).max())


def test_simulate_writes_a_run_as_aot(tmp_path, capsys):
    out = tmp_path / "run.fits"
    assert main(["simulate", "--steps", "12", "--burn-in", "2", "--magnitude", "10", "--out", str(out)]) == 0
    rec = read_aot(out)
    assert rec.pol_slopes.shape == (12, 408) and rec.magnitude == 10.0 and rec.best_fit_slopes is not None
    np.testing.assert_array_equal(rec.frame_numbers, np.arange(12))
    assert np.isfinite(rec.pol_slopes).all() and np.abs(rec.pol_slopes).max() > 0


def test_bad_telemetry_is_named(campaign, gemini, tmp_path):
    with pytest.raises(FileNotFoundError, match="no AOT file"):
        read_aot(tmp_path / "missing.fits")
    (rec,) = campaign_recordings(campaign["store"], [0])
    with pytest.raises(ValueError, match=r"\.fits"):
        write_aot(tmp_path / "x.nc", gemini, rec)
    no_mag = type(rec)(**{**rec.__dict__, "magnitude": None})
    with pytest.raises(ValueError, match="magnitude"):
        telemetry_open_loop_error([no_mag], gemini, {"persistence": "persistence"}, scale_arcsec=1.0)
    other = type(rec)(**{**rec.__dict__, "frame_rate_hz": 500.0})
    with pytest.raises(ValueError, match="frame rate"):
        telemetry_open_loop_error([other], gemini, {"persistence": "persistence"}, scale_arcsec=1.0)


def test_a_fits_file_that_is_not_aot_is_named(tmp_path):
    from astropy.io import fits

    path = tmp_path / "plain.fits"
    fits.PrimaryHDU(np.zeros((3, 3))).writeto(path)
    with pytest.raises(ValueError, match="not a readable AOT file"):
        read_aot(path)
    (tmp_path / "text.fits").write_text("not FITS")
    with pytest.raises(ValueError, match="not a FITS file"):
        read_aot(tmp_path / "text.fits")


def test_a_file_numbering_its_subapertures_otherwise_is_read_in_this_projects_order(campaign, gemini, tmp_path):
    (rec,) = campaign_recordings(campaign["store"], [0])
    s = to_aot(gemini, rec)
    nv, T = gemini.wfs.n_valid, len(rec.frame_numbers)
    perm = np.random.default_rng(1).permutation(nv)  # file index of this project's k-th subaperture
    grid = np.full(gemini.wfs.valid.numel(), -1, dtype=np.int32)
    grid[gemini.wfs.valid.numpy().reshape(-1)] = perm
    mask_image = aotpy.Image("SUBAPERTURE_MASK", grid.reshape(gemini.wfs.valid.shape))
    for w, flat in zip(s.wavefront_sensors, (rec.pol_slopes, rec.best_fit_slopes)):
        data = np.empty((T, 2, nv), dtype=np.float32)
        data[:, :, perm] = flat.reshape(T, 2, nv)
        w.subaperture_mask = mask_image
        w.measurements = aotpy.Image(w.measurements.name, data, unit="arcsec", time=w.measurements.time,
                                     metadata=w.measurements.metadata)
    path = tmp_path / "permuted.fits"
    s.write_to_file(path)
    back = read_aot(path)
    np.testing.assert_array_equal(back.pol_slopes, rec.pol_slopes)
    np.testing.assert_array_equal(back.best_fit_slopes, rec.best_fit_slopes)


def test_aoc_evaluate_scores_a_training_directory_beside_the_shipped_predictors(campaign, val_files, capsys):
    argv = ["evaluate", "--telemetry", *map(str, val_files), "--models", "linear", "--checkpoint",
            str(campaign["dense"]), "--no-progress", "--json"]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    assert set(got["wfe_rms_nm"]) == {"persistence", "linear", campaign["dense"].name}
    assert main(["evaluate", "--telemetry", str(val_files[0]), "--checkpoint", str(campaign["dense"]),
                 str(campaign["dense"]), "--no-progress"]) == 2  # one name, twice
    assert "taken" in capsys.readouterr().err


def test_aoc_evaluate_scores_every_shipped_linear_predictor_by_default():
    """As 02_training does: persistence, the pooled, noise-aware and spatio-temporal linear
    predictors, then the open-loop networks (no closed-loop fine-tune: it is judged in the loop)."""
    from aocompanion.cli.evaluate import _predictors
    from aocompanion.control.noise_aware_linear import NoiseAwareLinearPredictor
    from aocompanion.zoo import shipped

    predictors, scale = _predictors("medium", None)
    names = list(predictors)
    assert names[:4] == ["persistence", "linear", "linear_noise_aware", "linear_spatiotemporal"]  # 02_training's names
    nets = [e["name"].split("/")[1] for e in shipped.list_models("medium") if e["type"] == "network" and "fine_tune" not in e]
    assert sorted(names[4:]) == sorted(nets) and "dense_closed_loop" not in names
    assert isinstance(predictors["linear_noise_aware"], NoiseAwareLinearPredictor) and scale > 0
