"""The package installs anywhere: a wheel built from the checkout, installed outside it, finds
its shipped weights, loads a network by name and closes a loop with it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from tests.helpers import REPO

OUTSIDE = r"""
import json, os, sys
from pathlib import Path
import aocompanion
from aocompanion.artefacts import paths
from aocompanion.zoo import shipped
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams

assert paths.checkout() is None, paths.checkout()
ctrl = aocompanion.load_controller("medium/dense")
net = aocompanion.load_predictor("medium/dense")
cfg = preset("gemini")
params = SimParams.from_config(cfg, batch=2, seed=3, magnitude=[8.0, 12.0])
system = AOSystem(cfg)
from aocompanion.control.integrator import POLIntegrator
ds = system.run(params, ctrl, steps=30, burn_in=20, record_frames=[], warmup=POLIntegrator(0.35), switch_frame=20)
print(json.dumps({"package": aocompanion.__file__, "weights": str(shipped.weights_dir()), "root": str(paths.root()),
                  "strehl_k": [float(x) for x in ds.strehl_k.values], "kind": type(net).__name__}))
"""


def test_the_package_list_is_the_source_tree():
    # pyproject lists the packages (one is mapped from weights/): a new subpackage must be added there
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "aocompanion").rglob("__init__.py")}
    assert listed == tree | {"aocompanion._weights"}


@pytest.mark.slow
def test_a_wheel_installed_outside_the_checkout_loads_a_network_and_simulates(tmp_path):
    src = tmp_path / "src"  # the committed tree as it stands (uncommitted files included), not the checkout itself
    files = subprocess.run(["git", "-C", str(REPO), "ls-files", "--cached", "--others", "--exclude-standard"],
                           check=True, capture_output=True, text=True).stdout.split("\n")
    for rel in filter(None, files):
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            (src / rel).write_bytes((REPO / rel).read_bytes())
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)], check=True,
                   capture_output=True)
    wheel, = dist.glob("aocompanion-*.whl")
    site = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True, capture_output=True)
    # a fresh interpreter that sees the wheel and this environment's dependencies, not the
    # editable checkout (its finder lives in a .pth of this site-packages, which a path added
    # by PYTHONPATH does not run)
    env = {k: v for k, v in os.environ.items() if k not in ("AOC_HOME", "PYTHONPATH")}
    env.update(PYTHONPATH=os.pathsep.join([str(site), sysconfig.get_paths()["purelib"]]),
               HOME=str(tmp_path / "home"), XDG_DATA_HOME=str(tmp_path / "xdg"), OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-S", "-c", OUTSIDE], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert Path(out["package"]).is_relative_to(site)
    assert Path(out["weights"]) == site / "aocompanion" / "_weights"
    assert Path(out["root"]) == tmp_path / "xdg" / "aocompanion"  # outputs go to the user's data directory
    assert out["kind"] == "DenseCNN" and all(0 < s <= 1 for s in out["strehl_k"])
