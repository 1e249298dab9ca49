"""``ffotsmc identify``: the simulation subsystem's command (registered by cli.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from ffotsmc_cli.cli.common import check_out, write_out
from ffotsmc_cli.cli.common import fail as _fail


def _floats(spec: str, what: str) -> list[float]:
    try:
        return [float(v) for v in spec.replace(" ", "").split(",") if v]
    except ValueError:
        raise _fail(f"{what}: expected comma-separated numbers, got {spec!r}") from None


def identify_command(
    config: str = typer.Argument(..., help="Experiment TOML file or built-in config name."),
    duration: float = typer.Option(
        40.0, "--duration", help="Length of the excitation (s), all joints at once."
    ),
    amplitude_deg: str = typer.Option("8", "--amplitude-deg", help="Multisine peak (deg), one or per joint."),
    pose_deg: str | None = typer.Option(
        None, "--pose-deg", help="Identification pose (deg, per joint); default: the trajectory's mean pose."
    ),
    bandwidth_hz: float = typer.Option(4.0, "--bandwidth-hz", help="Bandwidth of the excitation PID (Hz)."),
    delay: int | None = typer.Option(
        None, "--delay", help="Measurement delay (samples); default: the plant's configured delay, else 0."
    ),
    passes: int = typer.Option(
        3, "--passes", min=1, max=10, help="Passes, each tracking with the previous pass's Mo, Co."
    ),
    fmt: str = typer.Option("toml", "--format", help="toml (table + snippet) | json"),
    out: Path | None = typer.Option(
        None, "--out", help="Also write the TOML snippet to this file (never replaced unless --force)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print the excitation and the limits it comes near; run nothing."
    ),
    yes: bool = typer.Option(
        False, "--yes", help="A real arm (CAN config without [plant.emulate]): move it without asking."
    ),
    log_dir: Path | None = typer.Option(
        None, "--log-dir", help="Wall-clock plants: folder for each pass's log (default: [log] dir)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on stderr."),
) -> None:
    """Excite each joint, fit the diagonal Mo, Co of eq. (2) by least squares, print a TOML snippet.

    On a CAN arm each pass is a run of the real-time loop with every safety stop
    active, logged like any run; the excitation stays inside [plant.safety] and
    starts and ends at rest at the trajectory's first point (see --dry-run).
    """
    import numpy as np

    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run.identify import (
        IdentificationStopped,
        _wall_clock,
        excitation_plan,
        identify,
    )
    from ffotsmc_cli.config.builtin import resolve_config

    if fmt not in ("toml", "json"):
        raise _fail(f"--format: expected toml or json, got {fmt!r}")
    if out is not None:
        check_out(out, "--out", force)  # before the arm moves
    from ffotsmc_cli.files import folder_problem

    for option, folder in (("--out", None if out is None else out.parent), ("--log-dir", log_dir)):
        if folder is not None and folder.exists() and not folder.is_dir():
            raise _fail(f"{option}: {folder} is not a folder")
        problem = None if folder is None else folder_problem(folder)
        if problem is not None:
            raise _fail(f"{option}: {folder}: {problem}")
    for name, v, lo in (("--duration", duration, 0.0), ("--bandwidth-hz", bandwidth_hz, 0.0)):
        if not (math.isfinite(v) and v > lo):
            raise _fail(f"{name}: must be a positive number, got {v}")
    if delay is not None and not 0 <= delay <= 1000:
        raise _fail(f"--delay: expected 0 ... 1000 samples, got {delay}")
    amps = _floats(amplitude_deg, "--amplitude-deg")
    if not amps or any(not (math.isfinite(a) and a > 0) for a in amps):
        raise _fail(f"--amplitude-deg: positive numbers needed, got {amplitude_deg!r}")
    path = resolve_config(config)
    try:
        exp, text = load_experiment(path)
        n = exp.n_joints
        from ffotsmc_cli.run.setup import MAX_SAMPLES

        h = exp.run.sample_time_s
        if duration / h > MAX_SAMPLES:
            raise _fail(f"--duration: {duration:g} s is more than {MAX_SAMPLES:.0e} samples at h = {h:g} s")
        if len(amps) not in (1, n):
            raise _fail(f"--amplitude-deg: expected 1 or {n} values, got {len(amps)}")
        pose = None
        if pose_deg is not None:
            vals = _floats(pose_deg, "--pose-deg")
            if not all(math.isfinite(v) for v in vals):
                raise _fail(f"--pose-deg: finite angles needed, got {pose_deg!r}")
            if len(vals) != n:
                raise _fail(f"--pose-deg: expected {n} values (one per joint), got {len(vals)}")
            pose = [math.radians(v) for v in vals]
        wall = _wall_clock(exp)
        if dry_run:
            if not wall:
                raise _fail('--dry-run: only for wall-clock (hardware) plants, such as plant.type = "can"')
            from ffotsmc_cli.run.identify import mean_pose
            from ffotsmc_cli.run.setup import nominal_model

            g = nominal_model(exp)
            p = np.array(pose) if pose is not None else mean_pose(exp)
            amp = np.broadcast_to(np.radians(np.array(amps, dtype=float)), (n,)).copy()
            typer.echo(excitation_plan(exp, p, amp, duration, g.mo, g.co), nl=False)
            return
        if wall and getattr(exp.plant, "emulate", None) is None and not yes:
            raise _fail("this moves a real arm: check what it will do with --dry-run, then give --yes")
        with _progress(not quiet, f"identify: {duration:g} s of excitation on {n} joint{'s' * (n > 1)}"):
            result = identify(
                exp,
                pose=None if pose is None else np.array(pose),
                amplitude_rad=np.radians(amps if len(amps) > 1 else amps[0]),
                duration_s=duration,
                bandwidth_hz=bandwidth_hz,
                delay_samples=delay,
                passes=passes,
                log_dir=None if log_dir is None else str(log_dir),
                config_text=text,
            )
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    except IdentificationStopped as exc:
        raise _fail(f"identification stopped: {exc}", 1) from None
    except FloatingPointError as exc:
        raise _fail(
            f"identification failed: {exc}; lower --amplitude-deg or --bandwidth-hz, or give a "
            "closer Mo guess in the config",
            1,
        ) from None
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise _fail(f"identification failed: {exc}", 1) from None
    snippet = result.toml_snippet(str(config))
    if fmt == "json":
        typer.echo(
            json.dumps(
                {
                    "pose_rad": result.pose.tolist(),
                    "amplitude_rad": result.amplitude.tolist(),
                    "delay_samples": result.delay_samples,
                    "joints": [
                        dict(name=nm, **vars(f))
                        for nm, f in zip(result.joint_names, result.fits, strict=True)
                    ],
                    "notes": result.notes,
                    "toml": snippet,
                },
                indent=2,
            )
        )
    else:
        typer.echo(result.table())
        for note in result.notes:
            typer.echo(f"note: {note}")
        typer.echo(snippet, nl=False)
    if out is not None:
        try:
            write_out(out, snippet, "--out", force)
        except OSError as exc:
            raise _fail(f"--out: cannot write {out}: {exc}", 1) from None
        typer.echo(f"wrote {out}", err=True)


def _progress(enabled: bool, what: str):  # noqa: ANN202 - a context manager
    """A spinner with the elapsed time on stderr while identification runs (a terminal only)."""
    import contextlib
    import sys

    if not (enabled and sys.stderr.isatty()):
        return contextlib.nullcontext()
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    columns = (SpinnerColumn(), TextColumn(what), TimeElapsedColumn())
    bar = Progress(*columns, console=Console(stderr=True), transient=True)
    bar.add_task(what, total=None)
    return bar


def register(app: typer.Typer) -> None:
    app.command("identify")(identify_command)
