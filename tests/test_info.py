"""``ffotsmc info``: a real run's summary, every way a run can end, timing and MAE rows."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from ffotsmc_cli.cli import app
from ffotsmc_cli.logs import JOINT_SIGNALS, LogWriter, read_log
from ffotsmc_cli.config.builtin import configs_dir

runner = CliRunner()
H = 0.002


def short_config(tmp_path: Path, seconds: float) -> Path:
    text = (configs_dir() / "siso" / "paper-fig3.toml").read_text()
    cfg = tmp_path / "fig3-short.toml"
    cfg.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {seconds}", text))
    return cfg


def arm_log(
    path: Path,
    *,
    status: str,
    reason: str = "",
    samples: int = 200,
    nan_last: bool = False,
    hardware: bool = False,
) -> None:
    """A 3-joint log with an end effector; errors e = 0.01 rad and ee - ee_d = 2 mm on x."""
    n = 3
    meta = {
        "name": "arm",
        "variant": "TSMCSPO",
        "sample_time_s": repr(H),
        "n_joints": str(n),
        "joint_names": json.dumps(["a", "b", "c"]),
        "revolute": json.dumps([True, True, False]),
        "version": "0.1.0",
        "git_revision": "0123456789abcdef",
        "planned_samples": "1000",
        "config": "configs/arm.toml",
        "plant": "can" if hardware else "pybullet",
    }
    w = LogWriter(path, n_joints=n, with_ee=True, metadata=meta, config_text="[run]\n", start_time_ns=10**18)
    for k in range(samples):
        sig = [np.zeros(n) for _ in JOINT_SIGNALS]
        sig[5] = np.array([0.01, -0.01, 0.004])  # e: rad, rad, m
        if nan_last and k == samples - 1:
            sig[0] = np.full(n, math.inf)
            sig[5] = np.full(n, math.nan)
        period = H + (1e-4 if hardware and k % 50 == 0 else 0.0)
        w.write(
            k,
            k * H,
            sig,
            np.array([0.5, 0.0, 0.3]),
            np.array([0.498, 0.0, 0.3]),
            period,
            3e-5,
            4e-4 if hardware else 0.0,
            hardware and k % 50 == 0,
        )
    w.finish(status, reason, extra={"wall_s": "0.5"})


def test_info_of_a_real_run(tmp_path: Path) -> None:
    log = tmp_path / "fig3.mcap"
    cfg = short_config(tmp_path, 0.5)
    res = runner.invoke(app, ["run", str(cfg), "--log", str(log), "-q"])
    assert res.exit_code == 0, res.stderr
    run_mae = float(re.search(r"MAE joint1 +([0-9.e+-]+) deg", res.stdout).group(1))

    res = runner.invoke(app, ["info", str(log)])
    assert res.exit_code == 0 and res.stderr == ""
    out = res.stdout
    assert re.search(r"(?m)^run +paper-fig3 \(FFOTSMCSPO, plant siso\)$", out)
    assert re.search(r"(?m)^config +.*fig3-short\.toml$", out)
    assert re.search(r"(?m)^version +ffotsmc 0\.1\.0, git ", out)
    assert re.search(r"(?m)^ended +completed$", out)
    assert re.search(r"(?m)^samples +250 of 250 planned at h = 2 ms$", out)
    assert re.search(r"(?m)^duration +0\.500 s of control time, [0-9.]+ s wall", out)
    assert re.search(r"(?m)/ffotsmc/tick +250 messages +\(ffotsmc_msgs/msg/ControlTick\)$", out)
    assert re.search(r"(?m)/joint_states +250 messages +\(sensor_msgs/msg/JointState\)$", out)
    assert re.search(r"(?m)^compute us +mean [0-9.e+-]+ +p50 ", out)
    assert re.search(r"(?m)^overruns +0$", out)
    info_mae = float(re.search(r"(?m)^MAE joint1 +([0-9.e+-]+) deg$", out).group(1))
    assert math.isclose(info_mae, run_mae, rel_tol=1e-5)  # eq. (37) over the same samples

    s = json.loads(runner.invoke(app, ["info", "--json", str(log)]).stdout)
    assert s["samples"] == 250 and s["planned_samples"] == 250 and s["variant"] == "FFOTSMCSPO"
    assert s["end"] == {
        "status": "completed",
        "text": "completed",
        "reason": "",
        "truncated": False,
        "damaged": False,
        "missing_ticks": [],
    }
    assert s["topics"]["/ffotsmc/tick"]["messages"] == 250
    assert s["timing"]["period_ms"]["mean"] == 2.0 and s["timing"]["overruns"] == 0

    res = runner.invoke(app, ["info", "--config", str(log)])
    assert res.exit_code == 0 and res.stdout == cfg.read_text()


def test_every_end_status_reads_out(tmp_path: Path) -> None:
    cases = {
        "completed": ("completed", ""),
        "interrupted": ("interrupted", "SIGINT after 200 samples"),
        "safety_stop": ("safety stop", "joint b velocity 2.4 rad/s > 2.2 rad/s"),
        "diverged": ("diverged", "non-finite state or torque at sample 199 (t = 0.398 s)"),
    }
    for status, (text, reason) in cases.items():
        path = tmp_path / f"{status}.mcap"
        arm_log(path, status=status, reason=reason, nan_last=status == "diverged")
        out = runner.invoke(app, ["info", str(path)]).stdout
        expected = text + (f": {reason}" if reason else "")
        assert re.search(rf"(?m)^ended +{re.escape(expected)}$", out), (status, out)
        assert "TRUNCATED" not in out


def test_mae_rows_units_and_a_diverged_last_tick(tmp_path: Path) -> None:
    path = tmp_path / "diverged.mcap"
    arm_log(path, status="diverged", reason="x", nan_last=True)
    s = json.loads(runner.invoke(app, ["info", "--json", str(path)]).stdout)
    # Over the 199 finite samples: |e| = 0.01 rad = 0.573 deg, 0.004 m = 4 mm; ee x off by 2 mm.
    assert math.isclose(s["mae"]["joint1"], math.degrees(0.01), rel_tol=1e-9)
    assert math.isclose(s["mae"]["joint3"], 4.0, rel_tol=1e-9)
    assert math.isclose(s["mae"]["x"], 2.0, rel_tol=1e-6) and s["mae"]["y"] == 0.0
    out = runner.invoke(app, ["info", str(path)]).stdout
    assert re.search(r"(?m)^MAE joint3 +4 mm$", out) and re.search(r"(?m)^MAE x +2 mm$", out)
    assert re.search(r"(?m)^MAE joint1 +0\.572958 deg$", out)


def test_hardware_timing_block(tmp_path: Path) -> None:
    path = tmp_path / "hw.mcap"
    arm_log(path, status="completed", hardware=True)
    s = json.loads(runner.invoke(app, ["info", "--json", str(path)]).stdout)
    t = s["timing"]
    assert t["overruns"] == 4  # ticks 0, 50, 100, 150
    assert math.isclose(t["jitter_us"]["max"], 100.0, rel_tol=1e-6)
    assert math.isclose(t["feedback_age_ms"]["max"], 0.4, rel_tol=1e-9)
    assert math.isclose(t["compute_us"]["p50"], 30.0, rel_tol=1e-9)
    out = runner.invoke(app, ["info", str(path)]).stdout
    assert re.search(r"(?m)^overruns +4$", out) and re.search(r"(?m)^fb age ms +mean", out)


def test_json_is_strict_for_a_log_killed_before_its_first_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    arm_log(full, status="completed", samples=20)
    data = full.read_bytes()
    offset = 8
    while data[offset] != 0x06:  # up to the first chunk record, as a kill before it would leave
        offset += 9 + int.from_bytes(data[offset + 1 : offset + 9], "little")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:offset])
    assert read_log(cut).samples == 0
    res = runner.invoke(app, ["info", "--json", str(cut)])
    assert res.exit_code == 0
    s = json.loads(res.stdout)  # no NaN: strict JSON
    assert s["samples"] == 0 and s["end"]["status"] == "truncated" and s["mae"] == {}
    assert "truncated" in res.stderr
