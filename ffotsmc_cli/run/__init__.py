"""Running an experiment: prepare a session (``setup.py``), then the loop its plant's clock asks for.

``lockstep.py`` runs simulated plants, ``realtime.py`` wall-clock plants (a CAN arm)
with the safety stops of ``safety.py``; ``compare.py`` runs one config per
variant in worker processes; ``identify.py`` fits Mo, Co of eq. (2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import ffotsmc_cli.config as C
from ffotsmc_cli.run.setup import RunResult, prepare


def run_experiment(
    exp: C.Experiment,
    config_text: str,
    *,
    variant: str | None = None,
    log_path: str | Path | None = None,
    progress: bool | None = None,
    config_label: str = "",
    dry_run: bool = False,
    controller: Any = None,
    overwrite: bool = False,
    view: Any = None,
) -> RunResult:
    """Run one experiment on its plant, logging every tick; the loop follows the plant's clock.

    ``dry_run`` (wall-clock plants only): read feedback and compute, never send.
    ``controller`` replaces the one built from the config (tests inject one that
    goes non-finite). Raises :class:`ConfigError` for what cannot be run; every
    end after the run has started is a status of the returned :class:`RunResult`.
    ``view``: a live view (``viewer.live.LiveViewSpec``).
    """
    from ffotsmc_cli.plants.base import plant_class

    try:
        wall = plant_class(exp.plant.type).clock == "wall"
    except ValueError as exc:
        raise C.ConfigError(f"plant.type: {exc}") from None
    if dry_run and not wall:
        raise C.ConfigError('--dry-run: only for wall-clock (hardware) plants, such as plant.type = "can"')
    extra = {"dry_run": str(dry_run).lower()} if wall else None
    session = prepare(
        exp,
        config_text,
        variant,
        log_path=log_path,
        config_label=config_label,
        controller=controller,
        extra_metadata=extra,
        overwrite=overwrite,
        view=view,
    )
    if wall:
        from ffotsmc_cli.run.realtime import run_realtime

        return run_realtime(session, dry_run=dry_run, progress=progress)
    from ffotsmc_cli.run.lockstep import run_lockstep

    return run_lockstep(session, progress=progress)
