"""The steps of ``ffotsmc reproduce``: the paper's evaluation as ``ffotsmc`` commands.

Every result is made by the command line itself, one command per step, run in the
report's folder with paths relative to it, so the command a report prints is the
command that ran, and it can be pasted to make that result again:

* section 4.1 / Fig. 3: ``compare siso/paper-fig3 --variants all,PID,ADRC`` with ``--plot``;
* Table 2 on the PyBullet and on the MuJoCo iiwa: ``compare`` of the assembly task
  (with ``--repeats`` where this version's ``compare`` has it: 20, or 2 with ``--quick``),
  then the Fig. 6-style error plot of its five sliding-mode logs (``compare LOGS --plot``);
* the three shipped sweeps: ``sweep`` then ``sweep report --format markdown --plot``;
* the tuned comparison: ``tune --variants all,PID,ADRC`` on the SISO case (30 trials)
  and on the first 10 s of the arm's task (25 trials), the budgets of the README.

``--quick`` keeps every step and shortens what costs time -- the arm's runs to a few
seconds, the sweeps to a few draws or cells of short runs (sweep files written to
``sources/``, their base configs named by absolute path), the tunings to a few trials
of short runs -- and each section says what it shortened.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Folders of a report, relative to it.
TABLES, FIGURES, LOGS, RESULTS, TUNE, SOURCES = "tables", "figures", "logs", "results", "tune", "sources"

#: The variants of a comparison: the paper's five, then the two baselines.
ALL = "all,PID,ADRC"
#: The five whose logs the Fig. 6-style plot shows (the PID's errors, up to 100 times
#: larger, would flatten the others).
SLIDING_MODE = ("FFOTSMCSPO", "FOTSMCSPO", "TSMCSPO", "FOSMCSPO", "SMCSPO")


@dataclass
class StepPlan:
    """One command (the arguments after ``ffotsmc``), or a function of the report's folder
    that gives them once the steps before have run (None: nothing to run, with why)."""

    argv: list[str] | Callable[[Path], list[str] | str]
    #: The file (relative) whose text is the step's output; else what it printed.
    out: str | None = None
    figures: list[str] = field(default_factory=list)
    #: Files or folders (relative) the step writes, listed in the report.
    files: list[str] = field(default_factory=list)
    #: The command of the README table (its marker, docs/reproduce.md) that the ``out``
    #: table must equal; "" when there is none or this run is shortened.
    readme: str = ""


@dataclass
class SectionPlan:
    key: str
    title: str
    steps: list[StepPlan]
    quick: str = ""
    #: Config or sweep files the section runs (built-in names resolved), hashed in the report.
    configs: list[str] = field(default_factory=list)
    about: str = ""
    #: Sources to write before the steps run: relative path -> text.
    sources: dict[str, str] = field(default_factory=dict)


def _builtin(name: str) -> Path:
    from ffotsmc_cli.config.builtin import resolve_config

    return resolve_config(name).resolve()


def _quick_sweep(name: str, changes: dict[str, Any], set_keys: dict[str, Any], axes: dict[str, list]) -> str:
    """A shipped sweep file made small: [sweep] keys changed, [set] keys added, the
    values of some grid axes cut; its base named by absolute path."""
    import tomli_w

    path = _builtin(f"sweeps/{name}")
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    sweep = doc["sweep"]
    sweep["base"] = str((path.parent / sweep["base"]).resolve())
    sweep["name"] = f"{sweep['name']}-quick"
    sweep.update(changes)
    doc.setdefault("set", {}).update(set_keys)
    for axis in doc.get("axis", []):
        key = axis["key"] if isinstance(axis["key"], str) else axis["key"][0]
        if key in axes:
            axis["values"] = axes[key]
    header = (
        f"# The shipped sweep sweeps/{name}, shortened for `ffotsmc reproduce --quick`:\n"
        f"# [sweep] {changes}, [set] {set_keys}, axes {axes}.\n"
    )
    return header + tomli_w.dumps(doc)


def _readme_command(config: str, repeats: int | None = None) -> str:
    """The command of a comparison's table as a README marker writes it."""
    more = f" --repeats {repeats}" if repeats else ""
    return f"ffotsmc compare configs/{config}.toml --variants {ALL}{more} --format markdown"


def _fig6(log_folder: str, figure: str) -> Callable[[Path], list[str] | str]:
    """``compare LOGS --plot`` of the five sliding-mode logs the comparison before wrote."""

    def argv(folder: Path) -> list[str] | str:
        # <compare folder>/FFOTSMCSPO.mcap, or <compare folder>/repeat-NNN/... with --repeats:
        # the first repeat's logs (its start is the config's own).
        found = sorted((folder / log_folder).rglob("FFOTSMCSPO.mcap"))
        if not found:
            return f"no logs of the comparison in {log_folder}/"
        run = found[0].parent
        logs = [run / f"{v}.mcap" for v in SLIDING_MODE if (run / f"{v}.mcap").exists()]
        return ["compare", *(str(p.relative_to(folder)) for p in logs), "--plot", figure]

    return argv


#: Repeats per cell of Table 2 where ``compare`` has ``--repeats`` (full: the README's; quick).
REPEATS = (20, 2)


def evaluation(quick: bool, jobs: int, repeats: bool = False) -> list[SectionPlan]:
    """The sections of the paper's evaluation, full or ``quick``, with ``jobs`` workers;
    ``repeats``: this version's ``compare`` has ``--repeats N`` (repeated runs, intervals)."""
    j = ["--jobs", str(jobs)]
    secs: list[SectionPlan] = []

    # --- section 4.1, Fig. 3 ---------------------------------------------------------------
    secs.append(
        SectionPlan(
            "siso-fig3",
            "SISO simulation, section 4.1 / Fig. 3",
            [
                StepPlan(
                    [
                        "compare",
                        "siso/paper-fig3",
                        "--variants",
                        ALL,
                        "--format",
                        "markdown",
                        "--out",
                        f"{TABLES}/siso-fig3.md",
                        "--log-dir",
                        f"{LOGS}/siso-fig3",
                        "--plot",
                        f"{FIGURES}/siso-fig3.png",
                        *j,
                    ],
                    out=f"{TABLES}/siso-fig3.md",
                    figures=[f"{FIGURES}/siso-fig3.png"],
                    files=[f"{TABLES}/siso-fig3.md", f"{LOGS}/siso-fig3/"],
                    readme=_readme_command("siso/paper-fig3"),
                )
            ],
            quick="nothing shortened: the SISO case runs its full 5 s" if quick else "",
            configs=[str(_builtin("siso/paper-fig3"))],
            about="Eq. (36) regulated to x_d = 0 under d = 10 sin 10t; the paper prints no numbers for "
            "Fig. 3, only the order (FFOTSMCSPO best, FOTSMCSPO next).",
        )
    )

    if repeats:  # the SISO case is cheap: its 20 repeats as the README's, --quick or not
        secs.append(
            SectionPlan(
                "siso-fig3-repeats",
                f"SISO simulation with {REPEATS[0]} paired repeats",
                [
                    StepPlan(
                        [
                            "compare",
                            "siso/paper-fig3",
                            "--variants",
                            ALL,
                            "--repeats",
                            str(REPEATS[0]),
                            "--format",
                            "markdown",
                            "--out",
                            f"{TABLES}/siso-fig3-repeats.md",
                            "--log-dir",
                            f"{LOGS}/siso-fig3-repeats",
                            *j,
                        ],
                        out=f"{TABLES}/siso-fig3-repeats.md",
                        files=[f"{TABLES}/siso-fig3-repeats.md", f"{LOGS}/siso-fig3-repeats/"],
                        readme=_readme_command("siso/paper-fig3", REPEATS[0]),
                    )
                ],
                quick="nothing shortened: 20 repeats of the full 5 s" if quick else "",
                configs=[str(_builtin("siso/paper-fig3"))],
                about="Each repeat starts within one encoder count of the config's start, the same draw "
                "for every variant; per cell the median and its 95 % interval (docs/reproducibility.md).",
            )
        )

    # --- section 4.2, Table 2, on both engines -------------------------------------------------
    short = ["--set", "run.duration_s=4"] if quick else []
    n_repeats = (REPEATS[1] if quick else REPEATS[0]) if repeats else None
    if n_repeats:
        short += ["--repeats", str(n_repeats)]
    for key, config, engine in (
        ("table2-pybullet", "sim-iiwa/assembly", "PyBullet"),
        ("table2-mujoco", "sim-iiwa-mujoco/assembly", "MuJoCo"),
    ):
        secs.append(
            SectionPlan(
                key,
                f"7-DOF experiment, section 4.2 / Table 2 and Fig. 6, simulated iiwa on {engine}",
                [
                    StepPlan(
                        [
                            "compare",
                            config,
                            "--variants",
                            ALL,
                            "--format",
                            "markdown",
                            "--out",
                            f"{TABLES}/{key}.md",
                            "--log-dir",
                            f"{LOGS}/{key}",
                            *short,
                            *j,
                        ],
                        out=f"{TABLES}/{key}.md",
                        files=[f"{TABLES}/{key}.md", f"{LOGS}/{key}/"],
                        readme="" if quick else _readme_command(config, n_repeats),
                    ),
                    StepPlan(
                        _fig6(f"{LOGS}/{key}", f"{FIGURES}/{key}-fig6.png"),
                        figures=[f"{FIGURES}/{key}-fig6.png"],
                    ),
                ],
                quick=(
                    "run.duration_s = 4 (2,000 samples) instead of the task's 37.5 s"
                    + (f", {n_repeats} repeats instead of {REPEATS[0]}" if n_repeats else "")
                    if quick
                    else ""
                ),
                configs=[str(_builtin(config))],
                about="The assembly task at 2 ms; joints in degrees, the end effector in mm. The paper's "
                "Table 2 is from its own robot: compare the ranking, not the magnitudes.",
            )
        )

    # --- the shipped sweeps ----------------------------------------------------------------------
    sweeps = (
        (
            "siso-montecarlo",
            "SISO Monte-Carlo robustness",
            {"samples": 6},
            {"run.duration_s": 1.0},
            {},
            "6 draws of 1 s instead of 40 of 2 s",
        ),
        (
            "siso-gain-mo-grid",
            "SISO grid: lambda1 = eta against the Mo error",
            {},
            {"run.duration_s": 1.0},
            {"controller.lambda1": [5.0, 20.0], "controller.Mo": [0.5, 1.5]},
            "a 2 x 2 grid (lambda1 = eta in {5, 20}, Mo x {0.5, 1.5}) of 1 s runs instead of 6 x 6 of 2 s",
        ),
        (
            "sim-iiwa-montecarlo",
            "Simulated iiwa Monte-Carlo robustness",
            {"samples": 2},
            {"run.duration_s": 2.0},
            {},
            "2 draws of 2 s instead of 20 of 37.5 s",
        ),
    )
    for name, title, changes, set_keys, axes, what in sweeps:
        sources: dict[str, str] = {}
        if quick:
            file = f"{SOURCES}/{name}-quick.toml"
            sources[file] = _quick_sweep(name, changes, set_keys, axes)
            sweep_arg, hashed = file, file
        else:
            sweep_arg, hashed = f"sweeps/{name}", str(_builtin(f"sweeps/{name}"))
        results = f"{RESULTS}/{name}.sqlite"
        secs.append(
            SectionPlan(
                f"sweep-{name}",
                title,
                [
                    StepPlan(["sweep", sweep_arg, "--out", results, *j], files=[results]),
                    StepPlan(
                        [
                            "sweep",
                            "report",
                            results,
                            "--format",
                            "markdown",
                            "--out",
                            f"{TABLES}/sweep-{name}.md",
                            "--plot",
                            f"{FIGURES}/sweep-{name}.png",
                        ],
                        out=f"{TABLES}/sweep-{name}.md",
                        figures=[f"{FIGURES}/sweep-{name}.png"],
                        files=[f"{TABLES}/sweep-{name}.md"],
                    ),
                ],
                quick=what if quick else "",
                configs=[hashed],
                sources=sources,
                about="Medians with 95 % bootstrap intervals, paired win rates, and the share of points "
                "at which the paper's full order holds (docs/sweeps.md).",
            )
        )

    # --- the tuned comparison ---------------------------------------------------------------------
    tunings = (
        (
            "siso-fig3",
            "siso/paper-fig3",
            30,
            [],
            "SISO, eq. (36)",
            ["--set", "run.duration_s=1"],
            3,
            "3 trials per controller of 1 s runs instead of 30 of 5 s",
        ),
        (
            "sim-iiwa-10s",
            "sim-iiwa/assembly",
            25,
            ["--set", "run.duration_s=10"],
            "simulated iiwa, first 10 s of the assembly task",
            ["--set", "run.duration_s=1"],
            2,
            "2 trials per controller of 1 s runs instead of 25 of 10 s",
        ),
    )
    for key, config, trials, sets, what, quick_sets, quick_trials, quick_what in tunings:
        n = quick_trials if quick else trials
        chosen = quick_sets if quick else sets
        secs.append(
            SectionPlan(
                f"tune-{key}",
                f"Fair comparison: each controller tuned with the same budget ({what})",
                [
                    StepPlan(
                        [
                            "tune",
                            config,
                            "--variants",
                            ALL,
                            "--trials",
                            str(n),
                            "--seed",
                            "0",
                            *chosen,
                            "--out",
                            f"{TUNE}/{key}",
                            "--storage",
                            f"sqlite:///{RESULTS}/tune-{key}.db",
                            "--format",
                            "markdown",
                            "--quiet",
                        ],
                        figures=[f"{TUNE}/{key}/{v}-history.png" for v in (*SLIDING_MODE, "PID", "ADRC")],
                        files=[f"{TUNE}/{key}/", f"{RESULTS}/tune-{key}.db"],
                    )
                ],
                quick=quick_what if quick else "",
                configs=[str(_builtin(config))],
                about="Optuna TPE (seed 0), each controller's own gains scaled in [1/10, 10], the same "
                "number of trials for each; the first table has the shared gains, the second the tuned "
                "ones (docs/tuning.md).",
            )
        )
    return secs
