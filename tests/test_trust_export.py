"""``ffotsmc export LOG.mcap --format csv|mat``.

Real logs of real runs, exported, and read back with other programs' readers
(Python's csv module, scipy's loadmat) and compared value for value with the
ticks as mcap's own reader and mcap-ros2-support's CDR decoder see them.
"""

from __future__ import annotations

import csv
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.io import loadmat

from conftest import PAPER_FIG3, ROOT, cli, write_config
from ffotsmc_cli.analysis.export import JOINT_UNITS, columns
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.logs import JOINT_SIGNALS, read_log
from ffotsmc_cli.run import run_experiment


@pytest.fixture(scope="module")
def iiwa_log(tmp_path_factory) -> Path:
    """A short run of the shipped 7-DOF config (end effector known)."""
    tmp = tmp_path_factory.mktemp("export")
    text = (ROOT / "configs/sim-iiwa/assembly.toml").read_text()
    text = text.replace('"../../trajectories/assembly.toml"', f'"{ROOT / "trajectories/assembly.toml"}"')
    exp, t = load_experiment(write_config(tmp, text.replace("[run]\n", "[run]\nduration_s = 0.4\n")))
    path = tmp / "iiwa.mcap"
    run_experiment(exp, t, log_path=path, progress=False)
    return path


@pytest.fixture(scope="module")
def siso_log(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("export-siso")
    text = PAPER_FIG3.read_text().replace("duration_s = 5.0", "duration_s = 2.0")
    text += "\n[log]\nchunk_size_bytes = 8192\n"  # several chunks, to damage one
    exp, t = load_experiment(write_config(tmp, text))
    path = tmp / "siso.mcap"
    run_experiment(exp, t, log_path=path, progress=False)
    return path


def decoded_ticks(path: Path) -> list:
    """Every tick message as mcap + mcap-ros2-support decode it, from the file's schema alone."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [dec for _s, ch, _m, dec in reader.iter_decoded_messages() if ch.topic == "/ffotsmc/tick"]


def expected_columns(ticks: list, joints: list[str], with_ee: bool) -> dict[str, list[float]]:
    """Column name -> values, built from the decoded messages and the documented naming."""
    out: dict[str, list[float]] = {"k": [m.k for m in ticks], "t_s": [m.t for m in ticks]}
    for sig in JOINT_SIGNALS:
        for j, jn in enumerate(joints):
            out[f"{sig}_{jn}_{JOINT_UNITS[sig][0]}"] = [getattr(m, sig)[j] for m in ticks]
    if with_ee:
        for sig in ("ee", "ee_d"):
            for i, axis in enumerate("xyz"):
                out[f"{sig}_{axis}_m"] = [getattr(m, sig)[i] for m in ticks]
    for sig in ("period_s", "compute_s", "feedback_age_s", "overrun"):
        out[sig] = [getattr(m, sig) for m in ticks]
    return out


def test_every_signal_has_a_unit():
    """Every signal of the built-in controllers' logs (the loop's, the sliding-mode
    family's and the baselines') has its unit tag."""
    from ffotsmc_cli.control.adrc import ADRC_SIGNALS
    from ffotsmc_cli.control.pid import PID_SIGNALS

    assert set(JOINT_UNITS) == set(JOINT_SIGNALS) | set(PID_SIGNALS) | set(ADRC_SIGNALS)


def test_csv_and_mat_hold_every_tick_of_the_log_exactly(iiwa_log, tmp_path):
    joints = [f"lbr_iiwa_joint_{j}" for j in range(1, 8)]
    want = expected_columns(decoded_ticks(iiwa_log), joints, with_ee=True)
    assert len(want["k"]) == 200
    proc = cli("export", str(iiwa_log), "--format", "csv", "--out", str(tmp_path / "a.csv"), check_rc=0)
    assert proc.stdout.strip() == f"wrote {tmp_path / 'a.csv'} (200 samples, csv)" and proc.stderr == ""
    with open(tmp_path / "a.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(want)  # the documented names, in message order
    assert "tau_lbr_iiwa_joint_5_Nm" in rows[0] and "xddot_d_lbr_iiwa_joint_1_rad_s2" in rows[0]
    got = np.array(rows[1:], dtype=float)
    for i, name in enumerate(rows[0]):
        np.testing.assert_array_equal(got[:, i], np.array(want[name], dtype=float), err_msg=name)

    cli("export", str(iiwa_log), "--out", str(tmp_path / "a.mat"), check_rc=0)  # format from the suffix
    mat = loadmat(tmp_path / "a.mat")
    # One N x n matrix per signal, its columns the joints (the CSV's columns, joined).
    assert [str(np.ravel(j)[0]) for j in mat["joints"].ravel()] == joints
    signals = [str(np.ravel(c)[0]) for c in mat["signals"].ravel()]
    assert signals[:3] == ["k", "t_s", "x"] and "tau" in signals and "ee_d" in signals
    assert mat["x"].shape == (200, 7) and mat["ee"].shape == (200, 3) and mat["k"].shape == (200, 1)
    assert str(mat["units"][0, 0]["tau"][0]) == "Nm" and str(mat["units"][0, 0]["ee"][0]) == "m"
    for name, values in want.items():
        sig, _, rest = name.partition("_lbr_iiwa_joint_")
        if rest:
            column = mat[sig][:, int(rest.split("_")[0]) - 1]
        elif name.startswith(("ee_x", "ee_y", "ee_z", "ee_d_")):
            sig, axis = name[:-2].rsplit("_", 1)
            column = mat[sig][:, "xyz".index(axis)]
        else:
            column = mat[name][:, 0]
        np.testing.assert_array_equal(column, np.array(values, dtype=float), err_msg=name)
    info = mat["ffotsmc"][0, 0]
    assert str(info["variant"][0]) == "FFOTSMCSPO" and str(info["status"][0]) == "completed"
    assert all(len(n) <= 63 and n.isidentifier() for n in want)  # MATLAB variable names


def test_out_is_never_overwritten_without_force(siso_log, tmp_path):
    out = tmp_path / "keep.csv"
    out.write_text("precious\n")
    proc = cli("export", str(siso_log), "--out", str(out), check_rc=2)
    assert proc.stderr == f"error: --out: {out} exists; give --force to replace it\n" and proc.stdout == ""
    assert out.read_text() == "precious\n"
    cli("export", str(siso_log), "--out", str(out), "--force", check_rc=0)
    assert out.read_text().startswith("k,t_s,x_joint1_rad,")
    assert oct(out.stat().st_mode & 0o777) != "0o600"  # not the temporary file's mode
    assert [p.name for p in tmp_path.iterdir()] == ["keep.csv"]  # no temporary left behind
    proc = cli("export", str(siso_log), "--out", str(tmp_path), check_rc=2)
    assert proc.stderr.strip() == f"error: --out: {tmp_path} is a directory"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    proc = cli("export", str(siso_log), "--out", str(fifo), "--force", check_rc=2, timeout=60)
    assert "not a regular file" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli("export", str(siso_log), "--format", "xlsx", "--out", str(tmp_path / "x"), check_rc=2)
    assert proc.stderr.strip() == "error: --format: expected csv or mat, got 'xlsx'"
    proc = cli("export", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "y.csv"), check_rc=2)
    assert proc.stderr.count("\n") == 1 and "log file not found" in proc.stderr
    assert not (tmp_path / "y.csv").exists()


def test_a_damaged_log_exports_its_intact_ticks_and_says_so(siso_log, tmp_path):
    data = siso_log.read_bytes()
    # A middle chunk's payload byte flipped: that chunk's ticks are lost, the rest stand.
    off, chunks = 8, []
    while data[off] != 0x0F:
        end = off + 9 + struct.unpack_from("<Q", data, off + 1)[0]
        if data[off] == 0x06:
            chunks.append((off, end))
        off = end
    assert len(chunks) > 4
    a, b = chunks[len(chunks) // 2]
    bad = bytearray(data)
    bad[(a + b) // 2] ^= 0x08
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(bad))
    log = read_log(damaged)
    assert log.damaged and log.missing and 0 < log.samples < 1000
    proc = cli("export", str(damaged), "--out", str(tmp_path / "d.csv"), check_rc=0)
    assert proc.stderr.startswith(f"warning: {damaged}: damaged: ")
    assert "missing ticks" in proc.stderr and f"exported the {log.samples} intact samples" in proc.stderr
    got = np.loadtxt(tmp_path / "d.csv", delimiter=",", skiprows=1)
    whole = {int(m.k): m for m in decoded_ticks(siso_log)}  # the undamaged file, decoded by mcap
    assert got.shape[0] == log.samples
    for row in got:
        m = whole[int(row[0])]
        assert row[2] == m.x[0] and row[1] == m.t
    lost = {k for lo, hi in log.missing for k in range(lo, hi)}
    assert lost and not lost & {int(k) for k in got[:, 0]}

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: (a + b) // 2])
    proc = cli("export", str(cut), "--format", "mat", "--out", str(tmp_path / "c.mat"), check_rc=0)
    assert "truncated" in proc.stderr
    mat = loadmat(tmp_path / "c.mat")
    n = read_log(cut).samples
    assert mat["k"].shape == (n, 1)
    np.testing.assert_array_equal(mat["k"].ravel(), np.arange(n))
    assert "truncated" in str(mat["ffotsmc"][0, 0]["incomplete"][0])


def test_joint_names_that_are_not_identifiers_are_made_so(siso_log):
    class Named:
        def __init__(self, log, names):  # noqa: ANN001
            self.__dict__.update(log.__dict__)
            self.data, self.joint_names, self.revolute, self.has_ee = log.data, names, [True], False
            self.joint_signals = log.joint_signals

    log = read_log(siso_log)
    assert columns(Named(log, ["1st joint"]))[2][0] == "x_j_1st_joint_rad"
    assert columns(Named(log, ["j" * 80]))[2][0] == "x_joint1_rad"  # too long for MATLAB: numbered
