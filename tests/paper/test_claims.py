"""aocompanion.paper.claims: each claim's rule on small synthetic results files with known gains,
the confidence-interval arithmetic against a hand computation, and "not run" for missing files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr

from aocompanion.paper import claims

# t(0.975, 2), from a table: the hand computation the Student-t interval is checked against
T_975_DF2 = 4.302652729911275


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    (tmp_path / "results").mkdir()
    return tmp_path


def _save(home, name, ds):
    ds.to_netcdf(home / "results" / f"{name}.nc", engine="h5netcdf")


def _strehl_ds(values: dict, dims: tuple[str, ...], coords: dict, **attrs) -> xr.Dataset:
    """strehl_k with dims ``("controller", *dims)`` from {controller: array over dims}."""
    names = list(values)
    s = np.stack([np.broadcast_to(np.asarray(values[c], float), tuple(len(coords[d]) for d in dims))
                  for c in names])
    return xr.Dataset({"strehl_k": (("controller", *dims), s)},
                      coords={"controller": names, **coords}, attrs=attrs)


BASE = np.array([0.60, 0.64, 0.68, 0.72])  # integrator, 4 simulations


def _mag_ds(dense_factor, lstm_factor, mags=(8.0, 16.0), integrator=None):
    """11_strehl_vs_magnitude: dims (magnitude, sim); factors broadcast over (magnitude, sim)."""
    n = len(BASE)
    integ = np.tile(BASE, (len(mags), 1)) if integrator is None else np.asarray(integrator, float)
    vals = {"integrator": integ,
            "integrator_opt": integ * 1.01,
            "linear": integ * 1.02,
            "adaptive": integ * 1.03,  # the best linear predictor
            "dense": integ * np.asarray(dense_factor, float),
            "lstm": integ * np.asarray(lstm_factor, float),
            "oracle": np.full((len(mags), n), 0.95)}
    return _strehl_ds(vals, ("magnitude", "sim"), {"magnitude": list(mags), "sim": np.arange(n)})


# ---------------------------------------------------------------------------- statistics

def test_student_t_interval_matches_a_hand_computation():
    st = claims.Stat.of([0.02, 0.05, 0.08])
    half = T_975_DF2 * 0.03 / math.sqrt(3)  # sd (ddof=1) of the three samples is 0.03
    assert st.n == 3 and st.mean == pytest.approx(0.05)
    assert st.lo == pytest.approx(0.05 - half) and st.hi == pytest.approx(0.05 + half)
    assert st.text() == f"+5.0 % [{100 * (0.05 - half):+.1f}, {100 * (0.05 + half):+.1f}]"
    assert not st.positive  # the interval includes 0


def test_paired_gain_is_per_simulation_ratio_minus_one():
    ref = np.array([0.5, 0.6, 0.7])
    st = claims.paired_gain(ref * np.array([1.02, 1.05, 1.08]), ref)
    assert st.mean == pytest.approx(0.05)
    assert st.hi - st.mean == pytest.approx(T_975_DF2 * 0.03 / math.sqrt(3))
    with pytest.raises(ValueError, match="unpaired"):
        claims.paired_gain(ref, ref[:2])


def test_a_single_simulation_has_no_interval_and_relies_on_the_sign():
    st = claims.Stat.of([0.01])
    assert st.n == 1 and math.isnan(st.lo) and st.positive and not st.negative
    assert st.text() == "+1.0 % (n=1, no CI)"


# ---------------------------------------------------------------------------- not run

def test_missing_results_give_not_run_for_every_claim(home):
    vs = claims.verdicts("quick")
    assert [v.number for v in vs] == list(range(1, 12))
    assert all(v.verdict == "not run" for v in vs), [(v.number, v.verdict) for v in vs]
    assert "not found" in vs[0].reason


def test_an_unknown_preset_is_not_run(home):
    assert all(v.verdict == "not run" for v in claims.verdicts("no-such-preset"))
    assert not (home / "results" / "no-such-preset").exists()


def test_reading_a_preset_never_run_creates_no_directory(home):
    claims.verdicts("medium")
    assert not (home / "results" / "medium").exists()


# ---------------------------------------------------------------------------- claim 1, 2

@pytest.mark.parametrize("factor, expected", [
    ([1.60, 1.62, 1.64, 1.66], "holds"),
    ([1.02, 1.04, 1.06, 1.08], "partly"),
    ([0.98, 1.02, 0.99, 1.01], "does not hold"),
])
def test_claim_1_faint_gain_rule(home, factor, expected):
    _save(home, "11_strehl_vs_magnitude", _mag_ds(factor, [1.0, 1.0, 1.0, 1.0]))
    v = claims.claim_01_faint_gain("quick")
    assert v.verdict == expected, v.reason
    assert v.values["judged"] == "dense"
    assert v.values["best_linear"] == "adaptive"
    g = np.asarray(factor) - 1
    assert v.values["gain_vs_integrator"]["dense"]["mean"] == pytest.approx(g.mean())
    assert v.values["gain_vs_best_linear"]["dense"]["mean"] == pytest.approx((np.asarray(factor) / 1.03 - 1).mean())
    assert "dense " + claims.Stat.of(g).text() in v.ours


def test_claim_1_judges_the_network_fixed_in_advance_not_the_better_one(home):
    # the ConvLSTM would reach +63 %, but the faint end is the dense network's (judged_network)
    _save(home, "11_strehl_vs_magnitude", _mag_ds([0.9] * 4, [1.60, 1.62, 1.64, 1.66]))
    v = claims.claim_01_faint_gain("quick")
    assert v.values["judged"] == "dense" and v.values["better_after_the_fact"] == "lstm"
    assert v.verdict == "does not hold", v.reason


def test_claim_2_judges_the_lstm_where_servo_lag_dominates_and_dense_where_noise_does(home):
    mags = (8.0, 16.0)
    up, down = [1.05] * 4, [0.95] * 4
    # the better network at each magnitude is the "wrong" one: judged on the fixed ones, it fails
    _save(home, "11_strehl_vs_magnitude", _mag_ds(np.vstack([up, down]), np.vstack([down, up]), mags))
    v = claims.claim_02_every_magnitude("quick")
    assert [v.values["per_magnitude"][k]["judged"] for k in ("8", "16")] == ["lstm", "dense"]
    assert v.verdict == "does not hold", v.reason
    (home / "results" / "11_strehl_vs_magnitude.nc").unlink()
    _save(home, "11_strehl_vs_magnitude", _mag_ds(np.vstack([down, up]), np.vstack([up, down]), mags))
    assert claims.claim_02_every_magnitude("quick").verdict == "holds"


@pytest.mark.parametrize("oracle_factor, reachable", [(1.3, False), (1.9, True)])
def test_claim_1_names_the_ceiling_and_says_when_the_papers_number_is_out_of_reach(home, oracle_factor, reachable):
    ds = _mag_ds([1.05] * 4, [1.0] * 4)
    ds["strehl_k"].loc[{"controller": "oracle"}] = ds.strehl_k.sel(controller="integrator") * oracle_factor
    _save(home, "11_strehl_vs_magnitude", ds)
    v = claims.claim_01_faint_gain("quick")
    assert v.values["reachable"] is reachable
    assert v.values["ceiling_gain_oracle_vs_integrator"]["mean"] == pytest.approx(oracle_factor - 1)
    # no dm-best-fit here: the oracle is the top; dense gains 5 % of the integrator's Strehl
    share = 0.05 / (oracle_factor - 1)
    assert v.values["removable_share"]["dense"] == pytest.approx(share)
    assert ("Not reachable as stated" in v.reason) is (not reachable)
    assert v.ceiling.startswith("oracle +") and f"dense {share:+.2f}" in v.ceiling
    assert v.verdict == "partly"  # the gain rule itself is unchanged


def test_claim_2_every_magnitude_leaves_out_lost_lock(home):
    mags = (8.0, 12.0, 16.0, 18.0)
    integ = np.tile(BASE, (4, 1))
    integ[3] = 0.05  # lost lock at 18: left out whatever the networks do there
    up = np.array([1.02, 1.03, 1.04, 1.05])
    dense = np.vstack([up, up, up, [0.5] * 4])
    lstm = np.vstack([up, np.ones((3, 4))])  # mag 8 is judged on the ConvLSTM (judged_network)
    _save(home, "11_strehl_vs_magnitude", _mag_ds(dense, lstm, mags, integ))
    v = claims.claim_02_every_magnitude("quick")
    assert v.verdict == "holds", v.reason
    assert v.values["lost_lock"] == [18.0] and v.values["fails"] == []

    dense[1] = [0.98, 1.02, 0.99, 1.01]  # not significant at 12
    _save(home, "11_strehl_vs_magnitude", _mag_ds(dense, lstm, mags, integ))
    v = claims.claim_02_every_magnitude("quick")
    assert v.verdict == "partly" and v.values["fails"] == [12.0] and "fails at: 12" in v.reason

    _save(home, "11_strehl_vs_magnitude", _mag_ds(np.full((4, 4), 0.97), np.full((4, 4), 0.98), mags, integ))
    assert claims.claim_02_every_magnitude("quick").verdict == "does not hold"


def test_claim_1_single_simulation_says_signs_only(home):
    ds = _mag_ds([1.1], [1.0]).isel(sim=[0])
    _save(home, "11_strehl_vs_magnitude", ds)
    v = claims.claim_01_faint_gain("quick")
    assert v.verdict == "partly" and "n=1, no CI" in v.ours and "signs only" in v.reason


# ---------------------------------------------------------------------------- claim 3

def _prior_ds(noprior_early_rms, noprior_late_rms):
    """rms_nm: integrator 200 nm, lstm 150 nm throughout; lstm_noprior ``noprior_early_rms``
    from the switch (frame 40) to frame 119, ``noprior_late_rms`` afterwards; ± a per-sim offset."""
    frames, sw, n = 200, 40, 4
    jitter = np.array([-3.0, -1.0, 1.0, 3.0])[:, None]
    rms = np.zeros((2, 4, n, frames))  # magnitude, controller, sim, frame
    rms[:, 0] = 200 + jitter
    rms[:, 1] = 150 + jitter
    rms[:, 2, :, :120] = noprior_early_rms + jitter
    rms[:, 2, :, 120:] = noprior_late_rms + jitter
    rms[:, 3] = 100
    return xr.Dataset({"rms_nm": (("magnitude", "controller", "sim", "frame"), rms)},
                      coords={"magnitude": [12.0, 16.0], "controller": ["integrator", "lstm", "lstm_noprior", "oracle"],
                              "sim": np.arange(n), "frame": np.arange(frames)}, attrs={"switch_frame": sw})


def test_claim_3_prior_rule(home):
    _save(home, "10_prior_effect", _prior_ds(150.0, np.array([195.0, 198.0, 200.0, 197.0])[:, None]))
    v = claims.claim_03_prior("quick")
    assert v.verdict == "holds", v.reason
    assert v.values["frames_after_switch"] == 160 and v.values["quarter_frames"] == 40
    assert "160 frames" in v.reason

    # worse than the prior network from the start, no trend: partly
    _save(home, "10_prior_effect", _prior_ds(170.0, 170.0))
    v = claims.claim_03_prior("quick")
    assert v.verdict == "partly" and v.values["pairs"]["lstm"]["worse_overall_magnitudes"] == 2

    # identical to the prior network: does not hold
    _save(home, "10_prior_effect", _prior_ds(150.0, 150.0))
    assert claims.claim_03_prior("quick").verdict == "does not hold"


# ---------------------------------------------------------------------------- claims 4, 5

def _sweep_ds(coord, xs, integ, dense, lstm):
    """dims (controller, sim, magnitude, coord); arrays given over (sim, coord), the same at mags 8, 16."""
    shape = (4, 2, len(xs))
    rep = lambda a: np.broadcast_to(np.asarray(a, float)[:, None, :], shape)  # noqa: E731
    return _strehl_ds({"integrator": rep(integ), "dense": rep(dense), "lstm": rep(lstm)},
                      ("sim", "magnitude", coord), {"sim": np.arange(4), "magnitude": [8.0, 16.0], coord: list(xs)})


SIMJ = np.array([-0.01, 0.0, 0.01, 0.02])[:, None]
INTEG_DROP = np.array([0.80, 0.60, 0.30]) + SIMJ  # over the sweep, mild → harsh
NET_GOOD = np.array([0.81, 0.70, 0.55]) + SIMJ + np.array([0.0, 0.003, -0.002, 0.001])[:, None]
NET_BAD = INTEG_DROP * np.array([1.0, 0.95, 0.90])  # falls faster than the integrator


@pytest.mark.parametrize("dense, lstm, expected", [
    (NET_GOOD, NET_GOOD, "holds"), (NET_GOOD, NET_BAD, "partly"), (NET_BAD, NET_BAD, "does not hold")])
def test_claim_4_wind_rule(home, dense, lstm, expected):
    _save(home, "13_wind_speed", _sweep_ds("wind_multiplier", [1.0, 5.0, 10.0], INTEG_DROP, dense, lstm))
    v = claims.claim_04_wind("quick")
    assert v.verdict == expected, v.reason
    assert v.values["per_magnitude"]["8"]["stress"] == 10.0


def test_claim_4_stress_point_skips_a_lost_integrator(home):
    integ = INTEG_DROP.copy()
    integ[:, 2] = 0.05
    _save(home, "13_wind_speed", _sweep_ds("wind_multiplier", [1.0, 5.0, 10.0], integ, NET_GOOD, NET_GOOD))
    v = claims.claim_04_wind("quick")
    assert v.values["per_magnitude"]["8"]["stress"] == 5.0 and v.values["per_magnitude"]["8"]["lost_lock"] == [10.0]
    assert "×10 left out" in v.reason and v.verdict == "holds"


def test_claim_5_r0_runs_from_the_largest_r0_down(home):
    xs = [0.05, 0.10, 0.20]  # the sweep arrays run mild → harsh: reverse them onto ascending r0
    _save(home, "14_r0", _sweep_ds("r0_m", xs, INTEG_DROP[:, ::-1], NET_GOOD[:, ::-1], NET_GOOD[:, ::-1]))
    v = claims.claim_05_r0("quick")
    assert v.verdict == "holds", v.reason
    assert v.values["ref"] == 0.20 and v.values["per_magnitude"]["8"]["stress"] == 0.05


# ---------------------------------------------------------------------------- claims 6, 7

def _single_ds(integ, dense, lstm, **attrs):
    """Single-run format: dims (magnitude, controller), a scalar sim coordinate."""
    ds = _strehl_ds({"integrator": integ, "dense": dense, "lstm": lstm}, ("magnitude",), {"magnitude": [8.0, 16.0]},
                    **attrs)
    return ds.assign_coords(sim=0)


@pytest.mark.parametrize("dense, lstm, expected", [
    ([0.86, 0.5], [0.87, 0.52], "holds"), ([0.86, 0.5], [0.84, 0.52], "partly"), ([0.84, 0.4], [0.84, 0.4], "does not hold")])
def test_claim_6_changing_wind_single_runs_use_signs(home, dense, lstm, expected):
    _save(home, "15_changing_wind", _single_ds([0.85, 0.45], dense, lstm))
    v = claims.claim_06_changing_wind("quick")
    assert v.verdict == expected and v.values["n_sims"] == 1
    assert "signs only" in v.reason and v.ours.startswith("n=1, no CI: ")


@pytest.mark.parametrize("dense6, lstm6, expected", [
    ([0.88, 0.55], [0.86, 0.53], "holds"),          # dense keeps +3.5/+10 %; lstm +1.2/+6 %: loses, stays above
    ([0.88, 0.55], [0.88, 0.55], "partly"),         # the LSTM loses nothing
    ([0.85, 0.50], [0.80, 0.45], "does not hold"),  # dense loses, the LSTM falls below the integrator
])
def test_claim_7_more_layers_rule(home, dense6, lstm6, expected):
    _save(home, "12_single_runs", _single_ds([0.85, 0.50], [0.88, 0.55], [0.88, 0.55]))
    _save(home, "16_more_layers", _single_ds([0.85, 0.50], dense6, lstm6, layers=6))
    v = claims.claim_07_more_layers("quick")
    assert v.verdict == expected, v.reason


# ---------------------------------------------------------------------------- claim 8

@pytest.mark.parametrize("dense_gain, expected", [
    ([[0.05, 0.05, 0.05]] * 4, "holds"),
    ([[0.02, 0.05, 0.08]] * 4, "does not hold"),                      # +6 pp, the same in every simulation
    # +3 pp between L0 = 10 and 100 m on average, but not in every simulation
    ([[0.02, 0.05, 0.09], [0.08, 0.05, 0.03], [0.00, 0.05, 0.11], [0.06, 0.05, 0.05]], "partly"),
])
def test_claim_8_outer_scale_rule(home, dense_gain, expected):
    integ = np.array([0.80, 0.79, 0.78]) + SIMJ
    dense = integ * (1 + np.asarray(dense_gain))
    _save(home, "17_outer_scale", _sweep_ds("L0_m", [10.0, 30.0, 100.0], integ, dense, integ * 1.05))
    v = claims.claim_08_outer_scale("quick")
    assert v.verdict == expected, v.reason


# ---------------------------------------------------------------------------- claim 9

def test_psd_wedges_follow_the_wind_direction():
    f = np.linspace(-1, 1, 33)
    inside, along, across = claims.psd_regions(f, f, 1.0, 45.0)
    ix = lambda v: int(np.argmin(np.abs(f - v)))  # noqa: E731
    # arrays are [fy, fx]; 45° is the fx = fy diagonal (both signs), across it fx = -fy
    assert along[ix(0.5), ix(0.5)] and along[ix(-0.5), ix(-0.5)] and not along[ix(-0.5), ix(0.5)]
    assert across[ix(-0.5), ix(0.5)] and not inside[ix(1.0), ix(1.0)] and not inside[ix(0), ix(0)]


def _psd_ds(bright_ratio, faint_ratio):
    f = np.linspace(-1, 1, 33).astype(np.float32)
    dirs = [0.0, 45.0]
    p = np.ones((3, 33, 33, 2, 2))  # controller, fy, fx, direction, magnitude
    for k, d in enumerate(dirs):
        inside, along, _ = claims.psd_regions(f, f, 1.0, d)
        for c in (1, 2):
            p[c, :, :, k, 0] = np.where(along, bright_ratio, 1.0)
            p[c, :, :, k, 1] = faint_ratio
    return xr.Dataset({"psd": (("controller", "fy", "fx", "direction_deg", "magnitude"), p)},
                      coords={"controller": ["integrator", "dense", "lstm"], "fy": f, "fx": f,
                              "direction_deg": dirs, "magnitude": [8.0, 16.0]})


@pytest.mark.parametrize("bright, faint, expected", [(0.5, 0.5, "holds"), (0.5, 2.0, "partly"), (2.0, 2.0, "does not hold")])
def test_claim_9_psd_rule(home, bright, faint, expected):
    _save(home, "18_psd", _psd_ds(bright, faint))
    v = claims.claim_09_psd("quick")
    assert v.verdict == expected, v.reason
    assert v.values["control_radius_per_m"] == 1.0  # no config: the grid's edge


def test_claim_9_control_radius_from_the_configuration():
    ds = xr.Dataset(attrs={"config_json": json.dumps({"telescope": {"diameter_m": 8.0}, "wfs": {"n_subapertures": 16}})})
    assert claims.control_radius_m(ds) == pytest.approx(1.0)


# ---------------------------------------------------------------------------- claim 10

@pytest.mark.parametrize("bright_lstm, faint_lstm, expected", [
    ([1.02, 1.03, 1.04, 1.05], [0.95, 0.96, 0.97, 0.98], "holds"),
    ([1.02, 1.03, 1.04, 1.05], [1.0, 1.0, 1.0, 1.0], "partly"),
    ([0.97, 1.03, 0.99, 1.01], [1.02, 1.03, 1.04, 1.05], "does not hold"),
])
def test_claim_10_lstm_vs_dense_rule(home, bright_lstm, faint_lstm, expected):
    _save(home, "11_strehl_vs_magnitude", _mag_ds(np.ones((2, 4)), np.vstack([np.ones(4), faint_lstm])))
    dense = np.broadcast_to(BASE[:, None], (4, 2))
    lstm = dense * np.asarray(bright_lstm)[:, None]
    _save(home, "13_wind_speed", _sweep_ds("wind_multiplier", [1.0, 10.0], dense, dense, lstm))
    v = claims.claim_10_lstm_vs_dense("quick")
    assert v.verdict == expected, v.reason
    assert v.values["servo_lag_point"]["wind_multiplier"] == 10.0
    assert v.values["noise_point"]["file"] == "11_strehl_vs_magnitude"


# ---------------------------------------------------------------------------- claim 11

def _infer(home, eager_p99, fast_p99):
    e = {"runtime": "eager", "precision": "fp32", "threads": 1, "p50_ms": eager_p99 * 0.7, "p99_ms": eager_p99}
    f = {"runtime": "openvino", "precision": "bf16", "threads": 1, "p50_ms": fast_p99 * 0.7, "p99_ms": fast_p99}
    doc = {"_meta": {"cpu_model": "Test CPU"},
           "cpu": {"dense": {"paper": {"eager-fp32-1t": e, "openvino-bf16-1t": f, "eager": e,
                                       "best": {"entry": "openvino-bf16-1t", **f}}}}}
    (home / "results" / "bench").mkdir(exist_ok=True)
    (home / "results" / "bench" / "infer.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("eager, fast, expected", [(4.0, 1.0, "holds"), (6.0, 1.0, "partly"), (10.0, 8.0, "does not hold")])
def test_claim_11_speed_rule(home, eager, fast, expected):
    _infer(home, eager, fast)
    v = claims.claim_11_speed("quick")
    assert v.verdict == expected, v.reason
    assert v.values["fastest"] == "openvino-bf16-1t" and "Test CPU" in v.reason
    assert v.values["eager_fp32_1t_rate_p99_hz"] == pytest.approx(1000 / eager)


# ---------------------------------------------------------------------------- table, dataset

def test_table_and_dataset(home):
    _save(home, "11_strehl_vs_magnitude", _mag_ds([1.02, 1.04, 1.06, 1.08], [1.0] * 4))
    table = claims.claims_table(("quick", "medium"))
    lines = table.strip().splitlines()
    assert lines[0] == ("| # | claim | paper | ours (quick) | ceiling (quick) | verdict (quick) | ours (medium) "
                        "| ceiling (medium) | verdict (medium) |")
    assert len(lines) == 2 + 11
    assert "**partly**" in lines[2] and "**not run**" in lines[2]
    d = claims.claims_dataset("quick")
    json.dumps(d, allow_nan=False)  # strict JSON: no NaN
    assert [c["number"] for c in d["claims"]] == list(range(1, 12))
    assert d["counts"]["partly"] >= 1 and sum(d["counts"].values()) == 11
    out = claims.save_claims("quick", home / "claims.json")
    assert json.loads(out.read_text())["claims"][0]["verdict"] == "partly"


def test_the_readme_verdicts_and_claims_md_are_written_from_the_results(home):
    from aocompanion.paper import reproduce

    _save(home, "11_strehl_vs_magnitude", _mag_ds([1.02, 1.04, 1.06, 1.08], [1.0] * 4))
    readme = home / "README.md"
    readme.write_text(f"intro\n\n{reproduce.README_BEGIN}\nOLD-TABLE\n{reproduce.README_END}\n\nafter\n")
    out = reproduce.write_claims("quick", ("quick", "medium"))
    assert out == home / "results" / "claims.md" and claims.claims_table(("quick", "medium")) in out.read_text()
    text = readme.read_text()
    rows = text.split(reproduce.README_BEGIN)[1].split(reproduce.README_END)[0].strip().splitlines()
    assert text.startswith("intro") and text.endswith("after\n") and "OLD-TABLE" not in text
    assert len(rows) == 2 + 11 and rows[2].startswith("| 1 | ") and "| partly |" in rows[2]
    assert rows[2].endswith("| not run |")  # no medium results here
    assert max(len(r) for r in rows) < 160  # one short line a claim; the numbers are in claims.md


def test_verdict_rejects_an_unknown_verdict():
    with pytest.raises(ValueError, match="not one of"):
        claims.Verdict(1, "c", "p", "o", "maybe", "r")


# ---------------------------------------------------------------------------- the high-gain guard

def _with_high_gain(ds, name, factor):
    """``ds`` plus a controller ``name`` whose Strehl is the best network's times ``factor``."""
    best = ds.strehl_k.sel(controller=["dense", "lstm"]).max("controller")
    extra = (best * factor).expand_dims(controller=[name])
    return xr.concat([ds, extra.to_dataset(name="strehl_k")], dim="controller")


@pytest.mark.parametrize("baseline", ["integrator_opt", "persistence"])
def test_claim_4_a_growing_gap_that_a_higher_gain_matches_is_not_prediction(home, baseline):
    ds = _sweep_ds("wind_multiplier", [1.0, 5.0, 10.0], INTEG_DROP, NET_GOOD, NET_GOOD)
    _save(home, "13_wind_speed", ds)
    assert claims.claim_04_wind("quick").verdict == "holds"  # the rule without a high-gain baseline
    (home / "results" / "13_wind_speed.nc").unlink()
    _save(home, "13_wind_speed", _with_high_gain(ds, baseline, 1.02))  # the baseline beats both networks
    v = claims.claim_04_wind("quick")
    assert v.verdict == "partly", v.reason  # only the two "keeps its Strehl" conditions remain
    assert "not prediction" in v.reason and baseline in v.reason
    assert v.values["per_magnitude"]["8"]["dense"]["beats_high_gain_baselines"] is False
    (home / "results" / "13_wind_speed.nc").unlink()
    _save(home, "13_wind_speed", _with_high_gain(ds, baseline, 0.9))  # the networks beat it: holds again
    assert claims.claim_04_wind("quick").verdict == "holds"


def test_claim_10_the_lstm_must_beat_the_high_gain_baselines_at_the_servo_lag_point(home):
    _save(home, "11_strehl_vs_magnitude", _mag_ds(np.ones((2, 4)), np.vstack([np.ones(4), 0.9 * np.ones(4)])))
    dense = np.broadcast_to(BASE[:, None], (4, 2))
    ds = _sweep_ds("wind_multiplier", [1.0, 10.0], dense, dense, dense * 1.1)
    _save(home, "13_wind_speed", ds)
    assert claims.claim_10_lstm_vs_dense("quick").verdict == "holds"
    (home / "results" / "13_wind_speed.nc").unlink()
    _save(home, "13_wind_speed", _with_high_gain(ds, "persistence", 1.01))
    v = claims.claim_10_lstm_vs_dense("quick")
    assert v.verdict == "partly" and "high-gain effect" in v.reason, v.reason
    assert v.values["servo_lag_point"]["lstm_beats_high_gain_baselines"] is False


def test_claim_6_one_marginal_condition_of_four_is_not_significant_after_holm(home):
    marginal, null = 1 + np.array([0.01, 0.02, 0.03, 0.04]), 1 + np.array([-0.02, 0.01, 0.0, -0.01])
    coords = {"magnitude": [8.0, 16.0], "sim": np.arange(4)}
    integ = np.tile(BASE, (2, 1))
    ds = _strehl_ds({"integrator": integ, "dense": integ * np.vstack([marginal, null]), "lstm": integ * null},
                    ("magnitude", "sim"), coords)
    _save(home, "15_changing_wind", ds)
    v = claims.claim_06_changing_wind("quick")
    # alone, dense at mag 8 is significant (CI low > 0); one of four, it is not (Holm)
    assert claims.paired_gain(ds.strehl_k.sel(controller="dense", magnitude=8.0).values,
                              integ[0]).positive
    assert v.verdict == "does not hold", v.reason
    assert "Holm" in v.reason


def test_claim_1_reads_the_papers_classical_loop_and_where_our_integrator_is_as_good_as_its(home):
    mags = (8.0, 12.0, 16.0)
    integ = np.vstack([BASE + 0.15, BASE - 0.16, BASE - 0.36])  # means 0.81, 0.50, 0.30
    ds = _mag_ds(np.full((3, 4), 1.1), np.ones((3, 4)), mags, integ)
    paper = (ds.strehl_k.sel(controller="integrator") * 0.8).expand_dims(controller=["integrator_paper"])
    ds = xr.concat([ds, paper.to_dataset(name="strehl_k")], dim="controller")
    _save(home, "11_strehl_vs_magnitude", ds)
    v = claims.claim_01_faint_gain("quick")
    assert v.values["gain_vs_integrator_paper"]["dense"]["mean"] == pytest.approx(1.1 / 0.8 - 1)
    w = v.values["where_integrator_is_papers"]
    assert w["magnitude_interpolated"] == pytest.approx(12 + (0.50 - 0.42) / (0.50 - 0.30) * 4)
    assert w["magnitude"] == 12.0 and w["gain"]["mean"] == pytest.approx(0.1)
    assert "integrator_paper" in v.reason and "vs integrator_paper: dense +37.5 %" in v.ours
    assert v.values["gain_vs_integrator_paper"]["dense"]["kind"] == "paired"


def test_claim_1_over_a_paper_loop_that_lost_lock_takes_the_ratio_of_the_means(home):
    """One of four simulations of integrator_paper at 0.5 % K Strehl: the paired mean of ratios
    would read +3 000 %; the claim quotes the gain of the means and says why."""
    ds = _mag_ds(np.full((2, 4), 1.1), np.ones((2, 4)))
    paper = ds.strehl_k.sel(controller="integrator").copy() * 0.8
    paper.loc[{"magnitude": 16.0, "sim": 0}] = 0.005
    ds = xr.concat([ds, paper.expand_dims(controller=["integrator_paper"]).to_dataset(name="strehl_k")],
                   dim="controller")
    _save(home, "11_strehl_vs_magnitude", ds)
    v = claims.claim_01_faint_gain("quick")
    g = v.values["gain_vs_integrator_paper"]["dense"]
    s_dense, s_paper = 1.1 * BASE, 0.8 * BASE
    s_paper[0] = 0.005
    assert g["kind"] == "ratio of means" and g["mean"] == pytest.approx(s_dense.mean() / s_paper.mean() - 1)
    assert claims.paired_gain(s_dense, s_paper).mean > 30  # what the mean of the ratios would say
    assert "vs integrator_paper (ratio of the means): dense" in v.ours
    assert "it lost lock in 1 of 4 simulations, so the gain is the ratio of the mean Strehls" in v.reason
