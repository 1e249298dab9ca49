"""Several configs, one column each: ``ffotsmc compare A.toml B.toml ...``.

Each config runs with its own ``controller.variant``; the columns are labelled by
variant, in the paper's order (``PAPER_ORDER``), so the table of the tuned
controllers is one command over the configs ``ffotsmc tune --variants all`` wrote.
The runs go to worker processes, as ``compare --variants`` does (``run/compare.py``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import ffotsmc_cli.config as C
from ffotsmc_cli.control.controller import PAPER_ORDER
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.setup import RunResult, StopFlag, utc_stamp


def _rank(v: str) -> int:
    return PAPER_ORDER.index(v) if v in PAPER_ORDER else len(PAPER_ORDER)


def _run(args: tuple) -> RunResult:
    exp, text, path, label = args
    return run_experiment(exp, text, log_path=path, progress=False, config_label=label)


def run_configs(
    loaded: Sequence[tuple[Path, C.Experiment, str]],
    *,
    log_dir: str | Path | None = None,
    jobs: int | None = None,
) -> list[RunResult]:
    """Run each (path, experiment, text) once with its own variant; results in the paper's order.

    Refused (ConfigError): two configs of one variant (the columns would clash), or
    configs of different plants (their rows would not match), or a hardware plant.
    """
    from ffotsmc_cli.plants.base import plant_class

    seen: dict[str, Path] = {}
    first = loaded[0][1]
    for path, exp, _ in loaded:
        v = exp.controller.variant
        if v in seen:
            raise C.ConfigError(f"{path}: {v}, as {seen[v]} is; compare takes one config per variant")
        seen[v] = path
        if exp.plant.type != first.plant.type or exp.n_joints != first.n_joints:
            raise C.ConfigError(
                f"compare: {path} runs another plant than {loaded[0][0]}; rows would not match"
            )
        if plant_class(exp.plant.type).clock == "wall":
            raise C.ConfigError("compare: several configs run on simulated plants only")
    order = sorted(loaded, key=lambda item: _rank(item[1].controller.variant))
    folder = Path(log_dir or first.log.dir) / f"{first.name}-configs-{utc_stamp()}"
    i = 1
    while folder.exists():
        folder = folder.with_name(f"{first.name}-configs-{utc_stamp()}-{i}")
        i += 1
    tasks = [(exp, text, folder / f"{exp.controller.variant}.mcap", str(p)) for p, exp, text in order]
    jobs = max(1, jobs or min(len(tasks), os.cpu_count() or 1))
    if jobs == 1:
        out = []
        for t in tasks:
            out.append(_run(t))
            if out[-1].status == "interrupted":
                break
        return out
    with StopFlag(), ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(_run, tasks))
