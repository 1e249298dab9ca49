"""`--set KEY=VALUE` overrides (config/overrides.py): parsed as TOML values, validated
like the file, and the effective config is what the log attaches."""

from __future__ import annotations

import tomllib

import pytest

from ffotsmc_cli.config import ConfigError, load_experiment
from ffotsmc_cli.config.builtin import resolve_config
from ffotsmc_cli.config.overrides import apply_overrides, parse_override, parse_overrides
from ffotsmc_cli.logs import read_log

from conftest import cli

SISO = resolve_config("siso/paper-fig3")


def test_values_are_toml_and_bare_words_are_strings() -> None:
    assert parse_override("controller.lambda1=5").value == 5
    assert parse_override("controller.eta=[10, 20]").value == [10, 20]
    assert parse_override('controller.variant="TSMCSPO"').value == "TSMCSPO"
    assert parse_override("controller.variant=TSMCSPO").value == "TSMCSPO"
    assert parse_override("plant.gui=true").value is True
    assert parse_override("run.duration_s=1e-1").value == pytest.approx(0.1)


@pytest.mark.parametrize(
    "spec, words",
    [
        ("controller.lambda1", "expected KEY=VALUE"),
        ("controller..lambda1=3", "not a dotted key"),
        ("controller.lambda1=1 2", "not a TOML value"),
        ("controller.lambda1*=x", "must be a number"),
        ("plant.x0+=[1]", "must be a number"),
    ],
)
def test_malformed_overrides_are_one_line(spec: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        parse_override(spec)


def test_scale_index_and_nested_tables() -> None:
    data = {"controller": {"Mo": [2.0, 4.0], "k1": 3.0}}
    out = apply_overrides(
        data,
        parse_overrides(
            ["controller.Mo*=0.5", "controller.k1+=2", "controller.Mo[1]=7", "plant.disturbance.kind=none"]
        ),
    )
    assert out == {"controller": {"Mo": [1.0, 7.0], "k1": 5.0}, "plant": {"disturbance": {"kind": "none"}}}
    assert data["controller"]["Mo"] == [2.0, 4.0]  # the input is not changed
    with pytest.raises(ConfigError, match="not in the config"):
        apply_overrides(data, parse_overrides(["controller.eta*=2"]))
    with pytest.raises(ConfigError, match="beyond"):
        apply_overrides(data, parse_overrides(["controller.Mo[5]=1"]))
    with pytest.raises(ConfigError, match="not a list"):
        apply_overrides(data, parse_overrides(["controller.k1[0]=1"]))


def test_overridden_config_is_validated_like_the_file() -> None:
    with pytest.raises(ConfigError, match=r"controller\.lamda1: unknown key"):
        load_experiment(SISO, parse_overrides(["controller.lamda1=3"]))
    with pytest.raises(ConfigError, match=r"controller\.eta: expected 1 value, got 2"):
        load_experiment(SISO, parse_overrides(["controller.eta=[1, 2]"]))
    exp, text = load_experiment(SISO, parse_overrides(["controller.lambda1*=2", "plant.x0=0.01"]))
    base, _ = load_experiment(SISO)
    assert exp.controller.lambda1 == [2 * base.controller.lambda1[0]]
    assert exp.plant.x0 == 0.01
    doc = tomllib.loads(text)
    # a scalar the file wrote stays a scalar in the effective config
    assert isinstance(doc["plant"]["m"], float)
    assert doc["plant"]["x0"] == 0.01
    assert "--set controller.lambda1*=2" in text


def test_run_attaches_the_effective_config(tmp_path) -> None:  # noqa: ANN001
    log = tmp_path / "o.mcap"
    cli(
        "run",
        "siso/paper-fig3",
        "--set",
        "run.duration_s=0.1",
        "--set",
        "plant.v0=0.5",
        "--log",
        str(log),
        "-q",
        check_rc=0,
    )
    doc = tomllib.loads(read_log(log).config_text)
    assert doc["run"]["duration_s"] == 0.1 and doc["plant"]["v0"] == 0.5
    assert read_log(log).samples == 50


def test_bad_set_on_the_command_line_exits_2() -> None:
    for args in (
        ("validate", "siso/paper-fig3", "--set", "controller.lamda1=3"),
        ("run", "siso/paper-fig3", "--set", "nokey"),
    ):
        r = cli(*args, check_rc=2)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
