"""Validation errors name the parameter and the accepted range (issue 2, item 6)."""

from __future__ import annotations

import math

import pytest
import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim.config import (
    AtmosphereConfig,
    DMConfig,
    GuideStarConfig,
    LoopConfig,
    SystemConfig,
    WFSConfig,
    preset,
)
from aocompanion.sim.params import SimParams


@pytest.mark.parametrize("make, name", [
    (lambda: AtmosphereConfig(r0_m=0.0), "atmosphere.r0_m"),
    (lambda: AtmosphereConfig(r0_m=-0.1), "atmosphere.r0_m"),
    (lambda: AtmosphereConfig(L0_m=0.0), "atmosphere.L0_m"),
    (lambda: AtmosphereConfig(L0_m=-5.0), "atmosphere.L0_m"),
    (lambda: AtmosphereConfig(cn2_fractions=(0.5, 0.4, 0.05)), "atmosphere.cn2_fractions"),
    (lambda: AtmosphereConfig(wind_speed_mps=(5.0, 10.0)), "atmosphere.wind_speed_mps"),
    (lambda: GuideStarConfig(magnitude=math.nan), "guide_star.magnitude"),
    (lambda: GuideStarConfig(magnitude=math.inf), "guide_star.magnitude"),
    (lambda: LoopConfig(delay_frames=-1), "loop.delay_frames"),
    (lambda: LoopConfig(gain=0.0), "loop.gain"),
    (lambda: LoopConfig(gain=2.0), "loop.gain"),
    (lambda: LoopConfig(gain=-0.3), "loop.gain"),
    (lambda: WFSConfig(mode="pyramid"), "wfs.mode"),
    (lambda: DMConfig(coupling=1.5), "dm.coupling"),
    (lambda: SystemConfig(dm=DMConfig(n_actuators=16)), "dm.n_actuators"),
    (lambda: SystemConfig(wfs=WFSConfig(n_subapertures=20)), "dm.n_actuators"),
    (lambda: preset("keck"), "preset"),
    (lambda: preset(overrides={"atmosphere.r00": 0.1}), "atmosphere.r00"),
    (lambda: POLIntegrator(gain=2.5), "gain"),
    (lambda: SimParams.from_config(preset(), batch=2, r0_m=torch.tensor([0.1, -0.1])), "r0_m"),
    (lambda: SimParams.from_config(preset(), batch=1, L0_m=0.0), "L0_m"),
    (lambda: SimParams.from_config(preset(), batch=1, magnitude=math.nan), "magnitude"),
])
def test_validation_errors_name_the_parameter(make, name):
    with pytest.raises(ValueError) as err:
        make()
    msg = str(err.value)
    assert name.split(".")[-1] in msg, msg
    print(msg)


def test_range_is_stated():
    with pytest.raises(ValueError, match=r"accepted range \(0, 2\)"):
        LoopConfig(gain=3.0)
    with pytest.raises(ValueError, match=r"n_subapertures \+ 1"):
        SystemConfig(dm=DMConfig(n_actuators=18))


def test_overrides_and_json_round_trip():
    cfg = preset("gemini", {"atmosphere.r0_m": 0.1, "atmosphere.wind_speed_mps": [1, 2, 3]})
    assert cfg.atmosphere.r0_m == 0.1 and cfg.atmosphere.wind_speed_mps == (1, 2, 3)
    assert SystemConfig.from_json(cfg.to_json()) == cfg
    # the gemini preset is design §1
    g = preset("gemini")
    assert (g.telescope.diameter_m, g.wfs.n_subapertures, g.dm.n_actuators, g.loop.frame_rate_hz,
            g.loop.delay_frames, g.loop.gain, g.science.wavelength_m) == (8.0, 16, 17, 800.0, 2, 0.35, 2.2e-6)
    assert g.atmosphere.cn2_fractions == (0.70, 0.25, 0.05)
    assert g.atmosphere.altitudes_m == (0.0, 4000.0, 10000.0)
