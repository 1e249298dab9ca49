"""The Python API: what the command line does, for notebooks and scripts (docs/api.md).

Run an experiment (:func:`run`), compare controllers (:func:`compare`,
:func:`compare_logs`), read a log (:func:`read_log`, :func:`log_frame`,
:func:`log_metadata`) and sweep and tuning results (:func:`sweep_frame`,
:func:`tune_frame`). The functions take what the commands take -- a config path or
built-in name, ``--set`` overrides as strings -- and raise
:class:`~ffotsmc_cli.config.ConfigError` or :class:`~ffotsmc_cli.logs.LogError`
with the commands' one-line messages instead of exiting.

The DataFrame functions need pandas (``pip install 'ffotsmc[pandas]'``); nothing
else here does. A DataFrame of a log has the columns of ``ffotsmc export`` (units in
the names: ``x_joint1_rad``, ``tau_joint1_Nm``, ``ee_x_m``), their units in
``df.attrs["units"]`` and the log's metadata in ``df.attrs["metadata"]``.

A Python process that imports this module keeps its CPU's build of the C maths
library, where the command line pins one (docs/reproducibility.md): on a CPU with
FMA, a number may differ in its last bits from the command's. The log records which
build ran (``libm`` in its provenance).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffotsmc_cli.analysis.mae import MaeTable, render
from ffotsmc_cli.logs import RunLog
from ffotsmc_cli.run.setup import RunResult

__all__ = [
    "Comparison",
    "compare",
    "compare_logs",
    "log_frame",
    "log_metadata",
    "read_log",
    "run",
    "sweep_frame",
    "table_frame",
    "tune_frame",
]


def _pandas() -> Any:
    try:
        import pandas
    except ImportError:
        raise ImportError("this needs pandas: pip install 'ffotsmc[pandas]'") from None
    return pandas


def _load(config: str | Path | None, sets: Sequence[str]) -> tuple[Path, Any, str]:
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.overrides import parse_overrides

    path = resolve_config(None if config is None else str(config))
    exp, text = load_experiment(path, parse_overrides(list(sets)))
    return path, exp, text


def run(
    config: str | Path | None = None,
    *,
    variant: str | None = None,
    sets: Sequence[str] = (),
    log: str | Path | None = None,
    overwrite: bool = False,
) -> RunResult:
    """``ffotsmc run CONFIG [--variant V] [--set K=V] [--log FILE]``: one experiment, logged.

    Returns the :class:`~ffotsmc_cli.run.setup.RunResult`: ``status``, ``mae`` (row ->
    deg or mm), ``log_path``, ``wall_s``, ``samples``. A run that diverges is a result
    (``status == "diverged"``), not an exception.
    """
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.run import run_experiment
    from ffotsmc_cli.run.controllers import resolve

    path, exp, text = _load(config, sets)
    if variant is not None:
        try:
            variant = resolve(exp, variant)[1]
        except ConfigError as exc:
            raise ConfigError(f"variant: {exc}") from None
    return run_experiment(
        exp, text, variant=variant, log_path=log, progress=False, config_label=str(path), overwrite=overwrite
    )


@dataclass
class Comparison:
    """A comparison's MAE table (eq. (37)) and its runs."""

    table: MaeTable
    results: list[RunResult] = field(default_factory=list)
    log_paths: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        """The table exactly as ``ffotsmc compare ... --format markdown`` prints it."""
        return render(self.table, "markdown")

    def frame(self) -> Any:
        """The table as a DataFrame (see :func:`table_frame`)."""
        return table_frame(self.table)

    @property
    def ranking(self) -> list[str]:
        return self.table.ranking()


def compare(
    config: str | Path,
    variants: str | None = "all",
    *,
    sets: Sequence[str] = (),
    jobs: int | None = None,
    log_dir: str | Path | None = None,
) -> Comparison:
    """``ffotsmc compare CONFIG --variants V``: the same experiment once per controller.

    ``variants``: ``"all"`` (the paper's five), a comma list with ``PID``, ``ADRC``, or
    None (the config's own controller). The runs go to worker processes as the
    command's do; logs to ``log_dir`` (default the config's ``log.dir``).
    """
    from ffotsmc_cli.analysis.mae import candidate_from_result, comparison_table
    from ffotsmc_cli.run.compare import run_variants
    from ffotsmc_cli.run.controllers import variant_list

    path, exp, text = _load(config, sets)
    names = variant_list(variants, exp)
    done = run_variants(exp, text, names, log_dir=log_dir, jobs=jobs, config_label=str(path), progress=False)
    notes = ["not run (interrupted): " + ", ".join(done.not_run)] if done.not_run else []
    table = comparison_table([candidate_from_result(r, exp.plant.type) for r in done.results], notes)
    return Comparison(table, list(done.results), [r.log_path for r in done.results])


def compare_logs(paths: Sequence[str | Path]) -> Comparison:
    """``ffotsmc compare A.mcap B.mcap ...``: the table of finished logs."""
    from ffotsmc_cli.analysis.mae import table_from_logs

    logs = [str(p) for p in paths]
    return Comparison(table_from_logs(logs), [], logs)


def table_frame(table: MaeTable) -> Any:
    """An MAE table as a DataFrame: one row per table row (joint1 ..., x, y, z), a
    ``unit`` column, then one column per controller (NaN for a failed run)."""
    pd = _pandas()
    data = {"unit": [table.units[r] for r in table.rows]}
    for c in table.columns:
        data[c] = [table.values[c].get(r, math.nan) for r in table.rows]
    df = pd.DataFrame(data, index=pd.Index(table.rows, name="row"))
    df.attrs["ranking"] = table.ranking()
    df.attrs["notes"] = list(table.notes)
    return df


def read_log(path: str | Path) -> RunLog:
    """A log in numpy arrays (``log.data["e"]``: samples x joints), with ``meta``,
    ``end``, ``config_text`` (``logs/reader.py``)."""
    from ffotsmc_cli.logs import read_log as _read

    return _read(path)


def _unit(name: str) -> str:
    """The unit a column name of ``ffotsmc export`` ends with ("" for k and overrun)."""
    from ffotsmc_cli.analysis.export import JOINT_UNITS

    units = sorted({u for pair in JOINT_UNITS.values() for u in pair} | {"m", "s"}, key=len, reverse=True)
    for u in units:
        if name.endswith("_" + u):
            return u
    return ""


def log_frame(log: str | Path | RunLog) -> Any:
    """Every tick of a log as a DataFrame, the columns of ``ffotsmc export`` (units in
    their names); ``attrs``: ``units`` (column -> unit), ``metadata``, ``end``, ``missing``
    (tick ranges lost to damage)."""
    from ffotsmc_cli.analysis.export import columns

    pd = _pandas()
    log = log if isinstance(log, RunLog) else read_log(log)
    cols = columns(log)
    df = pd.DataFrame({name: values for name, values in cols})
    df.attrs["units"] = {name: _unit(name) for name, _ in cols}
    df.attrs["metadata"] = dict(log.meta)
    df.attrs["end"] = dict(log.end or {})
    df.attrs["missing"] = list(log.missing)
    return df


def log_metadata(log: str | Path | RunLog) -> dict[str, Any]:
    """What a log says about its run: its metadata (JSON fields decoded: ``joint_names``,
    ``revolute``, ``provenance``, ...), ``status`` and ``reason`` (how it ended),
    ``samples``, and ``config_text`` (the effective config)."""
    log = log if isinstance(log, RunLog) else read_log(log)
    out: dict[str, Any] = {}
    for k, v in log.meta.items():
        if v[:1] in "[{":
            try:
                out[k] = json.loads(v)
                continue
            except ValueError:
                pass
        out[k] = v
    out["status"] = log.status
    out["reason"] = (log.end or {}).get("reason", "")
    out["samples"] = log.samples
    out["config_text"] = log.config_text
    out["problems"] = list(log.problems)
    return out


def sweep_frame(results: str | Path) -> Any:
    """A sweep results file as a DataFrame: one row per run (point, variant, status,
    reason, seed, wall_s, ...), the point's parameters as columns by their key, and the
    MAE of each row as ``mae_<row>_<unit>`` (deg or mm). ``attrs["sweep"]``: the file's
    sweep record (name, variants, base config, provenance)."""
    from ffotsmc_cli.sweep.store import ResultStore

    pd = _pandas()
    store = ResultStore.open_existing(results)
    try:
        points = {p["point"]: p for p in store.points()}
        rows = []
        for r in store.runs():
            p = points.get(r["point"], {})
            row = {k: v for k, v in r.items() if k not in ("mae", "max_error")}
            row["grid"], row["draw"] = p.get("grid"), p.get("draw")
            for key, value in (p.get("params") or {}).items():
                row[key] = value
            for name, v in r["mae"].items():
                unit = "mm" if name in ("x", "y", "z") else "deg"
                row[f"mae_{name}_{unit}"] = v
            rows.append(row)
        df = pd.DataFrame(rows)
        df.attrs["sweep"] = store.meta()
        return df
    finally:
        store.close()


def tune_frame(storage: str | Path, study: str | None = None) -> Any:
    """The trials of ``ffotsmc tune`` as a DataFrame: one row per trial of every study in
    ``storage`` (an Optuna URL or a SQLite file), or of ``study``; columns ``study``,
    ``variant``, ``number``, ``state``, ``value`` (the objective), ``outcome``, the
    sampled factors by their key, and ``mae_<row>`` of the trial's run."""
    import optuna

    pd = _pandas()
    url = str(storage)
    if "://" not in url:
        if not Path(url).is_file():
            raise FileNotFoundError(2, "no such tuning storage", url)
        url = f"sqlite:///{Path(url).resolve()}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = [study] if study else [s.study_name for s in optuna.get_all_study_summaries(url)]
    rows = []
    for name in names:
        st = optuna.load_study(study_name=name, storage=url)
        variant = st.user_attrs.get("variant", "")
        for t in st.trials:
            row: dict[str, Any] = {
                "study": name,
                "variant": variant,
                "number": t.number,
                "state": t.state.name,
                "value": t.value,
                "outcome": t.user_attrs.get("outcome", ""),
                "origin": t.user_attrs.get("origin", ""),
            }
            row.update(t.params)
            for r, v in dict(t.user_attrs.get("mae", {}) or {}).items():
                row[f"mae_{r}"] = math.nan if v is None else v
            rows.append(row)
    return pd.DataFrame(rows)
