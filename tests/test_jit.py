"""The compiled kernels (``ffotsmc_cli/jit.py``) are ready before the loop's first tick.

A kernel compiles (or loads from numba's cache) on its first call with a new
combination of argument types: about 0.4 s for the first of a process. Inside the
2 ms loop that is one very late tick, a stall a real-time loop must never have.
``run.setup.prepare`` therefore warms every kernel up with the types the loop
passes; these tests run the real loops (MuJoCo, PyBullet, SISO, the emulated CAN
arm over python-can's virtual bus) and check that the loop itself compiled
nothing: each kernel has the same signatures after the run as after the warm-up.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from numba.core.dispatcher import Dispatcher

from conftest import ROOT
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.config.overrides import parse_overrides
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.compare import _claim_folder
from ffotsmc_cli.run.setup import warm_up_for

CONFIGS = {
    "mujoco": ("sim-iiwa-mujoco/assembly.toml", ["run.duration_s=0.2"]),
    "pybullet": ("sim-iiwa/assembly.toml", ["run.duration_s=0.2"]),
    "siso": ("siso/paper-fig3.toml", ["run.duration_s=0.2"]),
    "can": ("can/emulated-iiwa.toml", ["run.duration_s=0.2"]),
}


def _signatures() -> dict[str, int]:
    """Every kernel of the loaded ffotsmc modules -> how many type signatures it has."""
    out = {}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("ffotsmc_cli"):
            continue
        for attr, obj in vars(mod).items():
            if isinstance(obj, Dispatcher):
                out[f"{obj.py_func.__module__}.{attr}"] = len(obj.signatures)
    return out


@pytest.mark.parametrize("plant", list(CONFIGS))
def test_the_loop_compiles_nothing_after_the_warm_up(plant, tmp_path):
    path, sets = CONFIGS[plant]
    exp, text = load_experiment(ROOT / "configs" / path, parse_overrides(sets))
    warm_up_for(exp)
    before = _signatures()
    assert before["ffotsmc_cli.control.controller._control_step"] >= 1
    assert before["ffotsmc_cli.run.safety._tick_check"] >= 1
    res = run_experiment(exp, text, log_path=tmp_path / "run.mcap", progress=False)
    assert res.status == "completed", res.reason
    assert _signatures() == before


def test_nan_and_inf_pass_through_the_kernels_instead_of_raising():
    """No fastmath and error_model="numpy": a non-finite measurement gives a non-finite
    torque (the controller of eq. (27), the drive's clip), which the tick check
    reports, and nothing raises inside a kernel."""
    from ffotsmc_cli.control.controller import VARIANTS, Gains, SlidingModeController
    from ffotsmc_cli.plants.arm_model import _clip
    from ffotsmc_cli.run.safety import NOT_FINITE, OUT_OF_LIMITS, _tick_check

    one = np.ones(2)
    ctrl = SlidingModeController(VARIANTS["FFOTSMCSPO"], Gains(one, one, one, one, one, one, one), 0.002)
    d = ctrl.step(np.array([0.1, np.nan]), np.zeros(2), np.zeros(2), np.zeros(2))
    assert np.isfinite(d.tau[0]) and np.isnan(d.tau[1])
    d = ctrl.step(np.array([0.1, np.inf]), np.zeros(2), np.zeros(2), np.zeros(2))
    assert not np.isfinite(d.tau[1])
    out = np.empty(3)
    _clip(np.array([np.nan, 5.0, -5.0]), np.full(3, 2.0), out)
    assert np.isnan(out[0]) and out[1] == 2.0 and out[2] == -2.0
    bounds = np.array([[1.0, 1.0], [0.0, 0.0], [3.0, 3.0]])  # tracking bound, mid, half-range
    z, errors, no_ee = np.zeros(2), np.zeros((1, 2)), np.zeros((0, 3))

    def check(x, xdot, tau, e):
        return _tick_check(0, x, xdot, tau, e, bounds, errors, np.zeros(3), no_ee, no_ee)

    assert check(z, z, z, z) == 0
    assert check(z, z, np.array([0.0, np.nan]), z) == NOT_FINITE
    assert check(np.array([0.0, 3.5]), z, z, z) == OUT_OF_LIMITS
    assert check(z, z, z, np.array([1.5, 0.0])) == OUT_OF_LIMITS
    assert errors.tolist() == [[1.5, 0.0]]  # the tick's error, recorded for the tables


def test_two_compares_started_in_the_same_second_get_their_own_folders(tmp_path):
    """mkdir claims the folder: an existence check before creating it let two
    compares of one config started in the same second share a folder, and the second
    one's runs failed on the first one's logs."""
    a = _claim_folder(tmp_path, "cfg-compare-20261217T000000Z")
    b = _claim_folder(tmp_path, "cfg-compare-20261217T000000Z")
    assert a != b and a.is_dir() and b.is_dir()
    assert b.name == "cfg-compare-20261217T000000Z-1"
    assert np.all([p.parent == tmp_path for p in (a, b)])
