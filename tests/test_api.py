"""The Python API (docs/api.md) and its example notebook, executed with nbclient.

Real runs of the SISO case, a real sweep and a real tuning (both tiny), read back as
DataFrames and compared with what the command line says of the same files.
"""

from __future__ import annotations

import json
import math
import sys

import pytest

from conftest import PAPER_FIG3, ROOT, cli

pd = pytest.importorskip("pandas")

import ffotsmc_cli.api as ff  # noqa: E402
from ffotsmc_cli.config import ConfigError  # noqa: E402


def test_compare_and_a_log_as_frames(tmp_path):
    cmp = ff.compare("siso/paper-fig3", variants="all,PID", sets=["run.duration_s=0.5"], log_dir=tmp_path)
    table = cmp.frame()
    assert list(table.columns) == ["unit", "FFOTSMCSPO", "FOTSMCSPO", "TSMCSPO", "FOSMCSPO", "SMCSPO", "PID"]
    assert table.loc["joint1", "unit"] == "deg" and table.attrs["ranking"] == cmp.ranking
    # The same table as the command prints from the same logs.
    from_logs = cli("compare", *cmp.log_paths, "--format", "markdown", check_rc=0).stdout
    assert cmp.markdown().splitlines()[:3] == from_logs.splitlines()[:3]

    log = next(p for p in cmp.log_paths if p.endswith("FFOTSMCSPO.mcap"))
    df = ff.log_frame(log)
    assert len(df) == 250 and df["t_s"].iloc[1] == pytest.approx(0.002)
    assert df.attrs["units"]["tau_joint1_Nm"] == "Nm" and df.attrs["units"]["xdot_joint1_rad_s"] == "rad_s"
    assert df.attrs["units"]["k"] == "" and df.attrs["metadata"]["variant"] == "FFOTSMCSPO"
    mae = df["e_joint1_rad"].abs().mean() * 180 / math.pi
    assert mae == pytest.approx(table.loc["joint1", "FFOTSMCSPO"], rel=1e-12)
    # The columns are those of `ffotsmc export --format csv`.
    csv = tmp_path / "ticks.csv"
    cli("export", log, "--format", "csv", "--out", str(csv), check_rc=0)
    assert csv.read_text().splitlines()[0].split(",") == list(df.columns)

    meta = ff.log_metadata(log)
    assert meta["status"] == "completed" and meta["samples"] == 250 and meta["joint_names"] == ["joint1"]
    assert isinstance(meta["provenance"], dict) and "cpu_model" in meta["provenance"]
    assert "[controller]" in meta["config_text"]


def test_run_returns_its_result_and_refuses_bad_input(tmp_path):
    res = ff.run(PAPER_FIG3, variant="SMCSPO", sets=["run.duration_s=0.2"], log=tmp_path / "a.mcap")
    assert res.status == "completed" and res.samples == 100 and set(res.mae) == {"joint1"}
    assert ff.read_log(tmp_path / "a.mcap").variant == "SMCSPO"
    with pytest.raises(ConfigError, match="variant"):
        ff.run(PAPER_FIG3, variant="NOPE")
    with pytest.raises(ConfigError, match="no_such_key"):
        ff.run(PAPER_FIG3, sets=["controller.no_such_key=1"])


def test_sweep_and_tune_results_as_frames(tmp_path):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        "[sweep]\n"
        f'name = "tiny"\nbase = {json.dumps(str(PAPER_FIG3))}\nvariants = ["FFOTSMCSPO", "SMCSPO"]\n'
        "samples = 1\nseed = 1\n"
        '[set]\n"run.duration_s" = 0.2\n'
        '[[axis]]\nkey = "plant.m"\nop = "scale"\ndistribution = "uniform"\nlow = 0.8\nhigh = 1.2\n'
    )
    results = tmp_path / "tiny.sqlite"
    cli("sweep", str(sweep), "--out", str(results), "--jobs", "1", "--quiet", check_rc=0)
    df = ff.sweep_frame(results)
    assert len(df) == 2 and set(df["variant"]) == {"FFOTSMCSPO", "SMCSPO"}
    assert set(df["status"]) == {"completed"} and "plant.m (x)" in df.columns
    assert df["mae_joint1_deg"].notna().all() and df.attrs["sweep"]["name"] == "tiny"

    db = tmp_path / "tune.db"
    cli(
        "tune",
        str(PAPER_FIG3),
        "--variant",
        "SMCSPO",
        "--trials",
        "2",
        "--set",
        "run.duration_s=0.2",
        "--out",
        str(tmp_path / "tuned" / "best.toml"),
        "--storage",
        f"sqlite:///{db}",
        "--quiet",
        check_rc=0,
    )
    tf = ff.tune_frame(db)
    assert len(tf) == 2 and set(tf["variant"]) == {"SMCSPO"} and tf["value"].notna().all()
    assert tf.loc[tf["number"] == 0, "origin"].item() == "config" and "controller.eta" in tf.columns
    with pytest.raises(FileNotFoundError):
        ff.tune_frame(tmp_path / "missing.db")

    # The same files in a report, without rerunning: what `ffotsmc report` does (tests/test_reproduce.py).
    from test_reproduce import check_page

    from ffotsmc_cli.report.inputs import build

    out = tmp_path / "report"
    build([str(results), str(db), str(tmp_path / "tuned")], out, "ffotsmc report ...")
    page = check_page(out / "report.html", quick=False)
    assert page.tables >= 3 and page.images == 2  # the sweep's plot, the tuning's history
    md = (out / "report.md").read_text()
    assert f"$ ffotsmc sweep report {results} --format markdown" in md and "| SMCSPO |" in md


def test_the_example_notebook_runs(tmp_path):
    """docs/api-example.ipynb, every cell, in a kernel of this interpreter."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    spec_dir = tmp_path / "kernels" / "ffotsmc-test"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "ffotsmc test",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    km = KernelManager(
        kernel_name="ffotsmc-test",
        kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(tmp_path / "kernels")]),
    )
    nb = nbformat.read(ROOT / "docs" / "api-example.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, km=km, timeout=120, resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "| joint1 | deg | **" in text  # the comparison table, printed
