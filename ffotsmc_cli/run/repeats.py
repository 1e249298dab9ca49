"""Repeated runs of a comparison (``compare --repeats N``): what a real rig varies.

One run of a config is one sample of the closed loop. Where a joint sticks and
slips under Coulomb friction, a change in the last bit of any number decides at
which tick it breaks away, and the MAE of such a row moves by percent
(docs/reproducibility.md): one run cannot rank variants that lie that close.
A repeat is the same experiment from a start that a real rig cannot tell apart
from the nominal one: the plant starts at

    q0_r = q0 + u_r,   u_r,j ~ Uniform(-c_j / 2, c_j / 2),

with c_j one count of joint j's encoder (``Plant.start_position``: 2 pi / 2^19 rad
on the simulated arms' default drive; the same resolution for the SISO plant of
eq. (36), which measures exactly). A rig homed to the same encoder reading starts
anywhere within that count, every time; nothing else of the run changes, so the
measurement model, the gains and the disturbance are those of the single run, and
the spread of the repeats is the sensitivity of the result itself. (Encoder noise
at the quantum level, the other perturbation every rig has, would add about
0.8 sigma = 0.23 counts to every measured error of the arm, 10-20 % of its
smallest MAE rows, and change what the table measures.)

The draws are paired: repeat r gives every variant the same u_r, from
``numpy.random.default_rng([seed, r])`` (PCG64, the same numbers on every
machine). Each repeat's start is a ``--set`` override of the config, so each log
records the config it ran (its effective config names the override) and
``run --from-log`` reruns that repeat exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import ffotsmc_cli.config as C
from ffotsmc_cli.config.overrides import parse_overrides
from ffotsmc_cli.plants.base import plant_class
from ffotsmc_cli.run.batch import batch_refusal
from ffotsmc_cli.run.compare import Comparison, _claim_folder, run_batched, run_tasks
from ffotsmc_cli.run.controllers import resolve
from ffotsmc_cli.run.setup import RunResult, utc_stamp

#: Most repeats one compare takes (each is a run per variant).
MAX_REPEATS = 10_000


def start_override(exp: C.Experiment, repeat: int, seed: int = 0) -> str:
    """The ``--set`` override that starts repeat ``repeat`` within one encoder count
    of the nominal start (module docstring)."""
    cls = plant_class(exp.plant.type)
    start = cls.start_position(exp.plant)
    if start is None:
        raise C.ConfigError(
            f"--repeats: plant type {exp.plant.type!r} declares no start position to vary "
            "(Plant.start_position)"
        )
    rng = np.random.default_rng([seed, repeat])
    u = rng.random(len(start.nominal))
    values = [
        q + (float(x) - 0.5) * c for q, x, c in zip(start.nominal, u.tolist(), start.count, strict=True)
    ]
    text = repr(values[0]) if start.scalar else "[" + ", ".join(repr(v) for v in values) + "]"
    return f"{start.key}={text}"


@dataclass
class Repeats:
    """The runs of a repeated comparison: ``results[r]`` are repeat r's runs."""

    variants: list[str]
    results: list[list[RunResult]] = field(default_factory=list)
    seed: int = 0
    stopped_by: str | None = None
    #: (repeat, variant) never started (after a stop).
    not_run: list[str] = field(default_factory=list)
    folder: Path | None = None

    @property
    def complete_repeats(self) -> list[list[RunResult]]:
        """The repeats in which every variant ran (a stop can leave the last one short)."""
        return [rs for rs in self.results if len(rs) == len(self.variants)]


def run_repeats(
    path: str | Path,
    sets: list[str],
    variants: list[str],
    repeats: int,
    *,
    seed: int = 0,
    log_dir: str | Path | None = None,
    jobs: int | None = None,
    config_label: str = "",
    progress: bool | None = None,
    base: C.Experiment | None = None,
) -> Repeats:
    """``repeats`` paired repeats of every variant of the config ``path`` (with the
    ``--set`` overrides ``sets``). Logs go to
    ``<log_dir>/<name>-compare-<stamp>/repeat-NNN/<VARIANT>.mcap``; the runs share the
    worker pool and the stop rules of :func:`~ffotsmc_cli.run.compare.run_tasks`.
    ``base``: the config already loaded from ``path`` with ``sets`` (not read again)."""
    import os

    if not 1 <= repeats <= MAX_REPEATS:
        raise C.ConfigError(f"--repeats: expected 1 to {MAX_REPEATS}, got {repeats}")
    if base is None:
        base, _ = C.load_experiment(path, parse_overrides(sets))
    names = list(dict.fromkeys(resolve(base, v)[1] for v in variants))  # checked before any run
    overrides = [start_override(base, r, seed) for r in range(repeats)]
    loaded = [C.load_experiment(path, parse_overrides([*sets, ov])) for ov in overrides]
    folder = _claim_folder(Path(log_dir or base.log.dir), f"{base.name}-compare-{utc_stamp()}")
    digits = max(3, len(str(repeats - 1)))
    tasks = []
    for r, (exp, text) in enumerate(loaded):
        sub = folder / f"repeat-{r:0{digits}d}"
        sub.mkdir()
        tasks += [(exp, text, v, sub / f"{v}.mcap", config_label, None) for v in names]
    jobs = max(1, jobs or min(len(tasks), os.cpu_count() or 1))
    if batch_refusal(base) is None:  # a MuJoCo arm: the repeats in batches (run/batch.py)
        done: Comparison = run_batched(tasks, jobs=jobs, progress=progress)
    else:
        done = run_tasks(tasks, jobs=jobs, progress=progress)
    out = Repeats(names, seed=seed, stopped_by=done.stopped_by, folder=folder)
    by_task = {(Path(r.log_path).parent.name, r.variant): r for r in done.results}
    for r in range(repeats):
        sub = f"repeat-{r:0{digits}d}"
        got = [by_task[(sub, v)] for v in names if (sub, v) in by_task]
        if got:
            out.results.append(got)
    out.not_run = [f"{t[3].parent.name}/{t[2]}" for t in tasks if (t[3].parent.name, t[2]) not in by_task]
    return out


def describe(exp: Any) -> str:
    """One line on what a repeat varies, for the table's notes."""
    start = plant_class(exp.plant.type).start_position(exp.plant)
    if start is None:
        return ""
    count = start.count[0]
    same = all(c == count for c in start.count)
    res = f"{count:.3g} rad" if same else "its joint's encoder count"
    return (
        f"each repeat starts {start.key} within one encoder count ({res}) of the config's, "
        "the same draw for every variant"
    )
