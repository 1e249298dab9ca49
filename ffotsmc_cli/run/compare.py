"""One config, several variants: the runs of a Table-2 comparison, in worker processes."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import ffotsmc_cli.config as C
from ffotsmc_cli.control.controller import canonical_variant
from ffotsmc_cli.plants.base import plant_class
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.setup import RunResult, StopFlag, utc_stamp


def _run_one(args: tuple) -> RunResult:
    exp, text, variant, path, label, view = args
    view = None if view is None else view.for_variant(variant)
    return run_experiment(
        exp, text, variant=variant, log_path=path, progress=False, config_label=label, view=view
    )


def run_variants(
    exp: C.Experiment,
    config_text: str,
    variants: list[str],
    *,
    log_dir: str | Path | None = None,
    jobs: int | None = None,
    config_label: str = "",
    view: Any = None,
) -> list[RunResult]:
    """Run the same experiment once per variant (everything else identical).

    Runs go to parallel processes when more than one core is available; logs go to
    ``<log_dir>/<name>-compare-<stamp>/<VARIANT>.mcap``. Ctrl-C (SIGINT, SIGTERM)
    stops the runs in progress (each closes its log as "interrupted") and starts
    no further one; the results returned are those of the runs that started.
    ``view``: a live view (``viewer.live.LiveViewSpec``), one recording per run.
    """
    from concurrent.futures import ProcessPoolExecutor

    variants = list(dict.fromkeys(canonical_variant(v) for v in variants))  # no duplicates
    for v in variants:
        exp.controller.orders_for(v)  # "custom" without orders fails here, before forking
    folder = Path(log_dir or exp.log.dir) / f"{exp.name}-compare-{utc_stamp()}"
    i = 1
    while folder.exists():
        folder = folder.with_name(f"{exp.name}-compare-{utc_stamp()}-{i}")
        i += 1
    tasks = [(exp, config_text, v, folder / f"{v}.mcap", config_label, view) for v in variants]
    jobs = max(1, jobs or min(len(tasks), os.cpu_count() or 1))
    if plant_class(exp.plant.type).clock == "wall":
        jobs = 1  # one arm: its runs one after the other, never two on the bus at once
    results: list[RunResult] = []
    if jobs <= 1 or len(tasks) == 1:
        for task in tasks:
            results.append(_run_one(task))
            if results[-1].status == "interrupted":
                break
        return results
    # SIGINT from a terminal reaches the workers too, which close their logs; the
    # parent only stops handing out the runs not yet started.
    with StopFlag() as stop, ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_run_one, t) for t in tasks]
        while not all(f.done() for f in futures):
            if stop.requested or any(
                f.done()
                and not f.cancelled()
                and f.exception() is None
                and f.result().status == "interrupted"
                for f in futures
            ):
                for f in futures:
                    f.cancel()
                break
            time.sleep(0.05)
        return [f.result() for f in futures if not f.cancelled()]
