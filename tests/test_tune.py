"""``ffotsmc tune``: it improves on the paper's gains, resumes after SIGKILL, refuses a bad
space in one line, and its best config reproduces the best trial bit for bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from conftest import PAPER_FIG3, cli

from ffotsmc_cli.logs import read_log
from ffotsmc_cli.tune.study import trial_outcome

SHORT = "run.duration_s=1.0"


def _study(storage: Path, name: str) -> optuna.Study:
    return optuna.load_study(study_name=name, storage=f"sqlite:///{storage}")


def _counted(storage: Path, name: str) -> int:
    try:
        trials = _study(storage, name).get_trials(deepcopy=False)
    except Exception:  # noqa: BLE001 - the study is not created yet
        return 0
    return sum(1 for t in trials if trial_outcome(t) is not None)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """SMCSPO on the SISO case (eq. (36)), 1 s, 12 trials, seeded."""
    d = tmp_path_factory.mktemp("tune")
    db = d / "s.db"
    r = cli(
        "tune", str(PAPER_FIG3), "--variant", "SMCSPO", "--trials", "12", "--set", SHORT,
        "--storage", f"sqlite:///{db}", "--study", "fig3", "--out", str(d / "best.toml"), "-q",
        cwd=d, check_rc=0,
    )  # fmt: skip
    return {"dir": d, "db": db, "out": d / "best.toml", "stdout": r.stdout}


def test_tuning_smcspo_beats_the_paper_gains(tuned: dict) -> None:
    d = tuned["dir"]
    paper = d / "paper.mcap"
    cli("run", str(PAPER_FIG3), "--variant", "SMCSPO", "--set", SHORT, "--log", str(paper), "-q", check_rc=0)
    paper_mae = json.loads(read_log(paper).end["mae"])["joint1"]
    study = _study(tuned["db"], "fig3")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(study.trials) == 12 and len(done) == 12
    # Trial 0 is the paper's gains; the default objective is dimensionless, each row's MAE
    # over that of the config's gains (a geometric mean over rows): 1 exactly for trial 0.
    assert done[0].user_attrs["origin"] == "config" and done[0].user_attrs["mae"]["joint1"] == paper_mae
    assert done[0].value == 1.0
    best = study.best_trial
    assert best.value == pytest.approx(best.user_attrs["mae"]["joint1"] / paper_mae, rel=1e-14)  # one row
    assert study.best_value < 0.5, (study.best_value, paper_mae)
    assert "importance controller." in tuned["stdout"] and (d / "best-history.png").stat().st_size > 1000


def test_the_written_config_validates_and_reproduces_the_best_trial(tuned: dict) -> None:
    out, d = tuned["out"], tuned["dir"]
    text = out.read_text()
    assert text.startswith("# Tuned by `ffotsmc tune` for SMCSPO: Optuna TPE sampler, seed 0.")
    assert 'variant = "SMCSPO"' in text
    cli("validate", str(out), check_rc=0)
    log = d / "rerun.mcap"
    cli("run", str(out), "--log", str(log), "-q", check_rc=0)
    best = _study(tuned["db"], "fig3").best_trial
    assert json.loads(read_log(log).end["mae"]) == best.user_attrs["mae"]
    assert best.value < 1.0  # better than the config's gains
    # never replaced: the same command again finds the study done and --out taken
    r = cli(
        "tune", str(PAPER_FIG3), "--variant", "SMCSPO", "--trials", "12", "--set", SHORT,
        "--storage", f"sqlite:///{tuned['db']}", "--study", "fig3", "--out", str(out), "-q",
    )  # fmt: skip
    assert r.returncode == 2 and "exists; give --force" in r.stderr and len(r.stderr.splitlines()) == 1


def test_compare_of_several_configs_labels_columns_by_variant_in_the_papers_order(
    tuned: dict, tmp_path: Path
) -> None:
    other = tmp_path / "tsmc.toml"
    other.write_text(
        PAPER_FIG3.read_text()
        .replace('variant = "FFOTSMCSPO"', 'variant = "TSMCSPO"')
        .replace("duration_s = 5.0", "duration_s = 1.0")
    )
    r = cli(
        "compare", str(tuned["out"]), str(other), "--format", "json", "--log-dir", str(tmp_path), check_rc=0
    )
    table = json.loads(r.stdout)
    assert list(table["mae"]) == ["TSMCSPO", "SMCSPO"]
    best = _study(tuned["db"], "fig3").best_trial
    assert table["mae"]["SMCSPO"]["joint1"] == best.user_attrs["mae"]["joint1"]
    r = cli("compare", str(other), str(other))
    assert r.returncode == 2 and "one config per variant" in r.stderr and "Traceback" not in r.stderr


def test_a_killed_tuning_resumes_from_its_sqlite_study(tmp_path: Path) -> None:
    db = tmp_path / "k.db"
    args = [
        "tune", str(PAPER_FIG3), "--variant", "TSMCSPO", "--trials", "16", "--set", "run.duration_s=0.4",
        "--storage", f"sqlite:///{db}", "--study", "k", "--out", str(tmp_path / "k.toml"), "-q",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args], stderr=subprocess.PIPE, text=True
    )
    t0 = time.monotonic()
    while _counted(db, "k") < 3:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = _study(db, "k").trials
    done = [t for t in before if trial_outcome(t) is not None]
    assert 3 <= len(done) < 16
    r = cli(*args, check_rc=0)
    assert f"{len(done)} were already done" in r.stdout
    after = _study(db, "k").trials
    assert sum(1 for t in after if trial_outcome(t) == "completed") == 16
    for a, b in zip(done, after, strict=False):  # the finished trials are kept as they were
        assert (a.number, a.params, a.value) == (b.number, b.params, b.value)
    assert (tmp_path / "k.toml").exists()


@pytest.mark.parametrize(
    "entry, words",
    [
        ('"controller.k1" = { low = 5.0, high = 1.0 }', "low must be below high"),
        ('"controller.kk" = { low = 1.0, high = 5.0 }', "controller.kk: unknown key"),
        ('"controller.k1" = { low = 0.0, high = 5.0, log = true }', "a log range needs low > 0"),
        ('"controller.k1[3]" = { low = 1.0, high = 5.0 }', "is not a list"),
        ('"controller.k1" = { low = 1.0, high = 5.0, step = 1 }', "step: unknown key"),
    ],
)
def test_a_bad_space_is_one_line_and_exit_2(tmp_path: Path, entry: str, words: str) -> None:
    space = tmp_path / "space.toml"
    space.write_text(f"[tune.space]\n{entry}\n")
    r = cli(
        "tune", str(PAPER_FIG3), "--space", str(space), "--trials", "2",
        "--storage", f"sqlite:///{tmp_path / 's.db'}", "--out", str(tmp_path / "b.toml"),
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: ") and words in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "b.toml").exists() and not (tmp_path / "s.db").exists()


def test_robust_tuning_on_dask_equals_the_same_tuning_in_process(tmp_path: Path) -> None:
    """Monte-Carlo draws of a sweep file, the same for every trial; Dask runs the trials
    (ask/tell in the parent, runs as sweep tasks) and finds the very same values."""
    from distributed import LocalCluster

    from ffotsmc_cli.tune.objective import Objective, robust_draws
    from ffotsmc_cli.tune.space import Param
    from ffotsmc_cli.tune.study import TuneSpec, run_study

    sweep = tmp_path / "mc.toml"
    sweep.write_text(
        f'[sweep]\nname = "mc"\nbase = "{PAPER_FIG3}"\nsamples = 5\nseed = 7\n'
        '[set]\n"run.duration_s" = 0.5\n'
        '[[axis]]\nkey = "plant.m"\nop = "scale"\ndistribution = "uniform"\nlow = 0.7\nhigh = 1.3\n'
        '[[axis]]\nkey = "plant.v0"\ndistribution = "uniform"\nlow = -0.5\nhigh = 0.5\n'
    )
    draws = robust_draws(str(sweep), 3, ["controller.k1"])
    assert len(draws) == 3 and len({o.value for d in draws for o in d if o.key == "perturbation.seed"}) == 3

    def spec(name: str) -> TuneSpec:
        return TuneSpec(
            PAPER_FIG3.resolve(), "FOSMCSPO", [Param("controller.k1", 2.0, 200.0, log=True)],
            [], Objective("mean", "p90", draws, str(sweep)), 4, 3, name,
            f"sqlite:///{tmp_path / name}.db",
        )  # fmt: skip

    local = run_study(spec("local"))
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        remote = run_study(spec("dask"), scheduler=cluster.scheduler_address)
    a, b = local.study.trials, remote.study.trials
    assert [t.params for t in a] == [t.params for t in b]
    assert [t.value for t in a] == [t.value for t in b] and all(t.value is not None for t in a)
    assert all(len(t.user_attrs["scores"]) == 3 for t in a)


def test_the_example_space_file_and_the_default_space_check_against_the_fig3_config() -> None:
    from ffotsmc_cli.config.experiment import read_document
    from ffotsmc_cli.tune.space import check_space, default_space, load_space

    from conftest import ROOT

    example = load_space(ROOT / "docs" / "spaces" / "siso-gains.toml")
    assert [p.key for p in example][-1] == "observer.eps" and example[4].scale
    check_space(example, PAPER_FIG3, [], "FFOTSMCSPO")
    default = default_space(read_document(PAPER_FIG3)[0]["controller"])
    assert [(p.key, p.low, p.high, p.log, p.scale) for p in default] == [
        (f"controller.{k}", 0.1, 10.0, True, True) for k in ("lambda1", "eta", "k1", "k2", "k3")
    ]


def test_hopeless_trials_are_pruned_between_draws_and_diverged_ones_fail(tmp_path: Path) -> None:
    """The running mean over the draws goes to Optuna's MedianPruner after each draw;
    a trial pruned after d draws ran only d; a run that diverges fails its trial."""
    from ffotsmc_cli.config.overrides import Override
    from ffotsmc_cli.tune.objective import Objective
    from ffotsmc_cli.tune.space import Param
    from ffotsmc_cli.tune.study import TuneSpec, open_study, run_study

    draws = tuple((Override("plant.disturbance.amplitude", "=", a),) for a in (5.0, 10.0, 20.0, 40.0))
    spec = TuneSpec(
        PAPER_FIG3.resolve(), "SMCSPO",
        [Param("controller.k1", 0.01, 1e6, log=True), Param("controller.eta", 1.0, 2000.0, log=True)],
        [Override("run.duration_s", "=", 0.3)], Objective("mean", "mean", draws, "amplitudes"), 16, 0,
        "prune", f"sqlite:///{tmp_path / 'p.db'}",
    )  # fmt: skip
    # trial 0: k1 = 1e6 leaves the tracking bound (or overflows) within 0.3 s: "diverged"
    open_study(spec).enqueue_trial({"controller.k1": 1e6, "controller.eta": 10.0})
    out = run_study(spec)
    trials = out.study.trials
    pruned = [t for t in trials if t.state == optuna.trial.TrialState.PRUNED]
    failed = [t for t in trials if t.state == optuna.trial.TrialState.FAIL]
    assert pruned, [(t.state, t.user_attrs.get("reason")) for t in trials]
    for t in pruned:
        steps = sorted(t.intermediate_values)
        assert steps == list(range(len(steps))) and len(steps) < len(draws)
        assert t.user_attrs["reason"] == f"after {len(steps)} draws"
        assert t.value == t.intermediate_values[steps[-1]]  # pruned at the running mean
    assert failed[0].number == 0 and failed[0].value is None and not failed[0].intermediate_values
    assert failed[0].user_attrs["reason"].startswith("draw 0: diverged: ")
    assert all(t.value is None and t.user_attrs["outcome"] == "failed" for t in failed)
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert all(len(t.user_attrs["scores"]) == len(draws) for t in done)
    assert all(t.value == pytest.approx(sum(t.user_attrs["scores"]) / len(draws)) for t in done)
    assert out.counts.get("pruned", 0) == len(pruned) and sum(out.counts.values()) == 16
