"""Every shipped config and trajectory file loads, validates and (if it is not a
hardware config) runs a few hundred steps -- one parametrised test, as
mujoco_menagerie's model test loads and steps every model."""

from __future__ import annotations

import math
import tomllib
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from conftest import ROOT
from ffotsmc_cli.run.controllers import make_controller
from ffotsmc_cli.run.setup import make_trajectory
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.config.pybullet import DEFAULT_URDF, resolve_urdf
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.config.trajectory_files import load_csv, load_waypoints

STEPS = 300  # 0.6 s at 2 ms
FILES = sorted(
    [p for p in (ROOT / "configs").rglob("*.toml")]
    + [p for p in (ROOT / "trajectories").iterdir() if p.is_file() and p.name != "README.md"]
)


def _urdf_limits(urdf: str) -> dict[str, tuple[float, float, float]]:
    out = {}
    for j in ET.parse(urdf).getroot().iter("joint"):
        lim = j.find("limit")
        if j.get("type") == "revolute" and lim is not None:
            out[j.get("name")] = (
                float(lim.get("lower")),
                float(lim.get("upper")),
                float(lim.get("velocity")),
            )
    return out


def _check_trajectory_file(path) -> None:  # noqa: ANN001
    if path.suffix == ".csv":
        header = next(ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#"))
        load_csv(path, sum(1 for c in header.split(",") if c.strip().startswith("x")))
        return
    assert path.suffix == ".toml", f"{path.name}: trajectories/ holds .toml waypoint or .csv files only"
    data = tomllib.loads(path.read_text())
    n = len(data["waypoint"][0]["position"])
    traj = load_waypoints(path, n)  # checks positions and speeds against the file's limits
    assert traj.duration_s > 0
    # The file's limits must lie inside the robot's own (the default iiwa's URDF, or the
    # robot its name says).
    scale = math.pi / 180 if data["units"] == "deg" else 1.0
    robot = {
        "assembly-panda.toml": "pybullet_data:franka_panda/panda.urdf",
        "assembly-xarm6.toml": "pybullet_data:xarm/xarm6_robot.urdf",
    }.get(path.name, DEFAULT_URDF)
    urdf = list(_urdf_limits(resolve_urdf(robot)).values())
    lim = data["limits"]
    for j in range(n):
        lo = np.broadcast_to(lim["position_min"], n)[j] * scale
        hi = np.broadcast_to(lim["position_max"], n)[j] * scale
        vmax = np.broadcast_to(lim["velocity_max"], n)[j] * scale
        tol = 1e-9  # the URDF writes its limits to 11 decimals
        assert urdf[j][0] - tol <= lo < hi <= urdf[j][1] + tol and vmax <= urdf[j][2], (path.name, j + 1)


def _check_sweep_file(path) -> None:  # noqa: ANN001
    """A shipped sweep: valid, its base valid at every point, and not an experiment."""
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.sweep.spec import check_sweep, load_sweep

    sweep = load_sweep(path)
    check_sweep(sweep)
    assert sweep.n_points >= 10 and sweep.variants
    with pytest.raises(ConfigError, match="is a sweep file"):
        load_experiment(path)


@pytest.mark.parametrize("path", FILES, ids=[p.relative_to(ROOT).as_posix() for p in FILES])
def test_shipped_file_loads_validates_and_runs(path, tmp_path):
    if path.is_relative_to(ROOT / "trajectories"):
        _check_trajectory_file(path)
        return
    if path.is_relative_to(ROOT / "configs" / "sweeps"):
        _check_sweep_file(path)
        return
    exp, text = load_experiment(path)
    traj = make_trajectory(exp)
    make_controller(exp)
    for variant in exp.controller.orders:
        make_controller(exp, variant)
    if exp.plant.type == "can":
        return  # a hardware config: validated, never run here
    if exp.plant.type == "pybullet" and traj.duration_s is not None:
        # The arm starts where its trajectory starts (no step at t = 0).
        x0 = traj.sample(0.0)[0]
        assert np.allclose(np.broadcast_to(exp.plant.initial_position, x0.shape), x0, atol=1e-9)
    short = exp.model_copy(
        update={"run": exp.run.model_copy(update={"duration_s": STEPS * exp.run.sample_time_s})}
    )
    res = run_experiment(short, text, log_path=tmp_path / "run.mcap", progress=False, config_label=str(path))
    assert res.status == "completed" and res.samples == STEPS, (res.status, res.reason)
    log = read_log(res.log_path)
    assert np.all(np.isfinite(log.data["x"])) and np.all(np.isfinite(log.data["tau"]))
    # Stable at the start: the tracking error stays below a degree (or a mm), or below the
    # initial error of a config that starts off its reference on purpose (a convergence study).
    bound = max(math.radians(1.0), 1.0001 * float(np.max(np.abs(log.data["e"][0]))))
    assert np.max(np.abs(log.data["e"])) < bound, np.max(np.abs(log.data["e"]), axis=0)
