"""``ffotsmc report INPUTS... --out DIR``: the report of existing results, without rerunning.

Inputs, each a path:

* a folder ``ffotsmc reproduce`` wrote (it holds ``sources/manifest.json``): its
  report rendered again into DIR, figures copied;
* the log folder of a ``compare --repeats`` (``repeat-NNN/`` folders of logs): its
  tables, what ``ffotsmc compare FOLDER --format markdown`` prints, and the first
  repeat's table and Fig. 6-style plot;
* ``.mcap`` logs, or folders of them (a compare's log folder): one section per
  folder, the MAE table of its logs (what ``ffotsmc compare LOGS --format markdown``
  prints) and their Fig. 6-style plot (``compare LOGS --plot``), with the commit,
  machine and library versions the first log records and the SHA-256 of its config;
* a sweep results file (``.sqlite``): ``sweep report --format markdown`` and ``--plot``,
  with the machine the sweep recorded and the hash of its base config;
* a tuning folder (``tune --variants ... --out FOLDER``: ``<VARIANT>.toml`` and
  ``<VARIANT>-history.png``): the tuned configs and their optimisation histories;
* a tuning's Optuna storage (SQLite): one row per study, its variant, trials, the
  objective of the config's own gains and the best one (this table is made by
  ``ffotsmc report`` itself, and says so).

Each table and figure is made here, in this process, by the same functions the
commands call, and is preceded by that command, with the paths as given.
"""

from __future__ import annotations

import json
import shlex
import shutil
import sqlite3
import time
from datetime import UTC, datetime
from pathlib import Path

from ffotsmc_cli.report.context import machine_of_log, sha256_file, sha256_text, this_machine
from ffotsmc_cli.report.render import write_report
from ffotsmc_cli.report.sections import Block, Report, Section, Step, split_output


class InputError(ValueError):
    """An input that cannot go into a report; one line for the user."""


def _q(p: str | Path) -> str:
    return shlex.quote(str(p))


def _key(path: Path, used: set[str]) -> str:
    base = "".join(c if c.isalnum() or c in "-_" else "-" for c in path.stem or path.name) or "input"
    key, i = base, 1
    while key in used:
        i += 1
        key = f"{base}-{i}"
    used.add(key)
    return key


def _is_sweep_results(p: Path) -> bool:
    return _tables(p) >= {"sweep", "points", "runs"}


def _tables(p: Path) -> set[str]:
    try:
        with open(p, "rb") as fh:
            if fh.read(16) != b"SQLite format 3\x00":
                return set()
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            return {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            db.close()
    except (OSError, sqlite3.Error):
        return set()


def classify(inputs: list[str]) -> list[tuple[str, Path, list[Path]]]:
    """(kind, path, logs) per input: ``manifest``, ``logs``, ``sweep``, ``tune``;
    InputError for anything else."""
    out: list[tuple[str, Path, list[Path]]] = []
    loose: dict[Path, list[Path]] = {}
    for raw in inputs:
        p = Path(raw)
        if not p.exists():
            raise InputError(f"{raw}: no such file or folder")
        if p.is_dir():
            if (p / "sources" / "manifest.json").is_file():
                out.append(("manifest", p, []))
                continue
            if sorted(p.glob("repeat-*/*.mcap")):
                out.append(("repeats", p, []))
                continue
            logs = sorted(p.glob("*.mcap"))
            if logs:
                out.append(("logs", p, logs))
                continue
            if sorted(p.glob("*.toml")):
                out.append(("tune", p, []))
                continue
            raise InputError(f"{raw}: a folder with no .mcap logs, tuned configs or reproduction in it")
        if p.suffix == ".mcap":
            loose.setdefault(p.parent, []).append(p)
        elif _is_sweep_results(p):
            out.append(("sweep", p, []))
        elif _tables(p) >= {"studies", "trials"}:
            out.append(("studies", p, []))
        else:
            raise InputError(
                f"{raw}: not a .mcap log, a sweep results file, a tuning's storage or a folder of them"
            )
    for parent, logs in loose.items():
        out.append(("logs", parent, logs))
    return out


def _logs_section(folder: Path, logs: list[Path], key: str, out: Path) -> Section:
    from ffotsmc_cli.analysis.mae import render, table_from_logs
    from ffotsmc_cli.analysis.plots import plot_comparison
    from ffotsmc_cli.logs import LogError, read_log

    try:
        first = read_log(logs[0])
    except LogError as exc:
        raise InputError(str(exc)) from None
    sec = Section(key, f"Comparison of the logs in {folder}")
    sec.machine = machine_of_log(first.meta)
    if first.config_text:
        sec.configs = [(f"{first.meta.get('config', '?')} (as logged)", sha256_text(first.config_text))]
    args = " ".join(_q(p) for p in logs)
    t = time.monotonic()
    step = Step(command=f"ffotsmc compare {args} --format markdown")
    try:
        step.blocks = split_output(render(table_from_logs([str(p) for p in logs]), "markdown"))
        step.status, step.exit_code = "done", 0
    except LogError as exc:
        step.blocks, step.status, step.exit_code = [Block("text", f"error: {exc}\n")], "failed", 2
    step.wall_s = time.monotonic() - t
    sec.steps.append(step)
    fig = f"figures/{key}.png"
    t = time.monotonic()
    plot = Step(command=f"ffotsmc compare {args} --plot {_q(out / fig)}")
    try:
        plot_comparison([str(p) for p in logs], out / fig)
        plot.blocks, plot.status, plot.exit_code = [Block("figure", fig, caption=fig)], "done", 0
    except (LogError, OSError) as exc:
        plot.blocks, plot.status, plot.exit_code = [Block("text", f"error: {exc}\n")], "failed", 1
    plot.wall_s = time.monotonic() - t
    sec.steps.append(plot)
    ran = []
    for p in logs:
        try:
            end = read_log(p).end or {}
        except LogError:
            continue
        ran.append(f"{p.name}: {end.get('status', '?')}")
    sec.about = "Runs: " + "; ".join(ran) + "." if ran else ""
    return sec


def _repeats_section(folder: Path, key: str, out: Path) -> Section:
    """A finished ``compare --repeats``: its tables from the logs (``compare FOLDER``), and
    the first repeat's Fig. 6-style plot."""
    from ffotsmc_cli.analysis.repeats import render_repeats, tables_from_folder
    from ffotsmc_cli.logs import LogError

    first = sorted(p for p in folder.glob("repeat-*") if p.is_dir())[0]
    sec = _logs_section(first, sorted(first.glob("*.mcap")), key, out)
    sec.title = f"Comparison with repeats, the logs in {folder}"
    t = time.monotonic()
    step = Step(command=f"ffotsmc compare {_q(folder)} --format markdown")
    try:
        tables, _ = tables_from_folder(folder, ["mae"], band=0.02, cutoff_hz=20.0)
        text = render_repeats(tables, "markdown", [f"logs: {folder}"], {"band": 0.02, "hf_cutoff_hz": 20.0})
        blocks = split_output(text)
        for b in blocks:
            b.kind = "markdown" if b.kind == "text" else b.kind
        step.blocks = blocks
        step.status, step.exit_code = "done", 0
    except (LogError, OSError, ValueError) as exc:
        step.blocks, step.status, step.exit_code = [Block("text", f"error: {exc}\n")], "failed", 2
    step.wall_s = time.monotonic() - t
    sec.steps = [step, sec.steps[1]]  # the repeats' tables, then the first repeat's plot
    return sec


def _sweep_section(path: Path, key: str, out: Path) -> Section:
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.sweep.report import build_report, plot_report, render_report
    from ffotsmc_cli.sweep.store import ResultStore

    try:
        store = ResultStore.open_existing(path)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    try:
        meta = store.meta()
        sec = Section(key, f"Sweep {meta.get('name', path.stem)} ({path})")
        if meta.get("base_text"):
            sec.configs = [(f"{meta.get('base', 'base config')} (as stored)", sha256_text(meta["base_text"]))]
        sec.machine = machine_of_log(
            {"provenance": meta.get("provenance", "{}"), "version": meta.get("version", "?")}
        )
        t = time.monotonic()
        step = Step(command=f"ffotsmc sweep report {_q(path)} --format markdown")
        step.blocks = split_output(render_report(build_report(store), "markdown"))
        step.status, step.exit_code, step.wall_s = "done", 0, time.monotonic() - t
        fig = f"figures/{key}.png"
        t = time.monotonic()
        plot = Step(command=f"ffotsmc sweep report {_q(path)} --plot {_q(out / fig)}")
        try:
            plot_report(store, out / fig, None, True)
            plot.blocks, plot.status, plot.exit_code = [Block("figure", fig, caption=fig)], "done", 0
        except (ValueError, OSError) as exc:
            plot.blocks, plot.status, plot.exit_code = [Block("text", f"error: {exc}\n")], "failed", 1
        plot.wall_s = time.monotonic() - t
        sec.steps += [step, plot]
        return sec
    finally:
        store.close()


def _tune_section(folder: Path, key: str, out: Path) -> Section:
    sec = Section(key, f"Tuned configs in {folder}")
    configs = sorted(folder.glob("*.toml"))
    sec.configs = [(str(p), sha256_file(p)) for p in configs]
    step = Step(command=f"ls {_q(folder)}", status="done", exit_code=0, wall_s=0.0)
    step.blocks = [Block("text", "\n".join(p.name for p in sorted(folder.iterdir())) + "\n")]
    for png in sorted(folder.glob("*-history.png")):
        rel = f"figures/{key}-{png.name}"
        shutil.copyfile(png, out / rel)
        step.blocks.append(
            Block("figure", rel, caption=f"{png.name}: the optimisation history `ffotsmc tune` drew")
        )
    sec.about = (
        "The tables of these configs are made by running them: `ffotsmc compare "
        + " ".join(_q(p) for p in configs)
        + " --format markdown` (not run by `ffotsmc report`)."
    )
    sec.steps.append(step)
    return sec


def _studies_section(path: Path, key: str) -> Section:
    """The studies of a tuning's Optuna storage: one row per study."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    url = f"sqlite:///{path.resolve()}"
    sec = Section(key, f"Tuning studies in {path}")
    t = time.monotonic()
    lines = [
        "| study | variant | objective | trials completed | config's gains (trial 0) | best | best trial |",
        "|---|---|---|---|---|---|---|",
    ]
    for summary in optuna.get_all_study_summaries(url):
        st = optuna.load_study(study_name=summary.study_name, storage=url)
        done = [tr for tr in st.trials if tr.value is not None]
        first = next((tr for tr in st.trials if tr.user_attrs.get("origin") == "config"), None)
        best = min(done, key=lambda tr: tr.value) if done else None
        lines.append(
            f"| {summary.study_name} | {st.user_attrs.get('variant', '?')} | "
            f"{st.user_attrs.get('objective', '?')} | {len(done)} | "
            + (f"{first.value:.5g}" if first is not None and first.value is not None else "-")
            + " | "
            + (f"{best.value:.5g} | {best.number}" if best is not None else "- | -")
            + " |"
        )
    step = Step(command=f"ffotsmc report {_q(path)}", status="done", exit_code=0)
    step.blocks = [Block("table", "\n".join(lines) + "\n")]
    step.wall_s = time.monotonic() - t
    sec.steps.append(step)
    sec.about = "Each study's objective (lower is better) for the config's own gains and the best trial's."
    return sec


def _manifest_sections(folder: Path, out: Path, used: set[str]) -> tuple[list[Section], Report]:
    from ffotsmc_cli.report.sections import Report as R

    try:
        rep = R.from_json(json.loads((folder / "sources" / "manifest.json").read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{folder}: its sources/manifest.json is not readable ({exc})") from None
    for sec in rep.sections:
        sec.machine = sec.machine or rep.machine
        used.add(sec.key)
        for step in sec.steps:
            for block in step.blocks:
                if block.kind == "figure":
                    src = folder / block.content
                    rel = f"figures/{sec.key}-{Path(block.content).name}"
                    if src.is_file() and src.resolve() != (out / rel).resolve():
                        shutil.copyfile(src, out / rel)
                    block.content = rel
            step.files = [str(folder / f) for f in step.files]
    return rep.sections, rep


def build(inputs: list[str], out: Path, command: str) -> Report:
    """The report of ``inputs`` (see the module docstring), written to ``out``."""
    kinds = classify(inputs)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    rep = Report(
        title="FFOTSMCSPO results: report of existing logs and results",
        machine=this_machine(),
        started_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        command=command,
    )
    used: set[str] = set()
    for kind, path, logs in kinds:
        if kind == "manifest":
            sections, old = _manifest_sections(path, out, used)
            rep.sections += sections
            rep.quick = rep.quick or old.quick
        elif kind == "repeats":
            rep.sections.append(_repeats_section(path, _key(path, used), out))
        elif kind == "logs":
            rep.sections.append(_logs_section(path, logs, _key(path, used), out))
        elif kind == "sweep":
            rep.sections.append(_sweep_section(path, _key(path, used), out))
        elif kind == "studies":
            rep.sections.append(_studies_section(path, _key(path, used)))
        else:
            rep.sections.append(_tune_section(path, _key(path, used), out))
    rep.wall_s = time.monotonic() - t
    failed = [s.key for s in rep.sections if s.status == "failed"]
    rep.ending = "completed" if not failed else f"completed; failed: {', '.join(failed)}"
    write_report(rep, out)
    return rep
