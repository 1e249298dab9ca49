"""``ffotsmc init MODEL --out my-arm.toml``: a first config for a new arm (``run/init.py``)."""

from __future__ import annotations

import math
import os
import re
import tempfile
import textwrap
from pathlib import Path

import typer

from ffotsmc_cli.cli.common import check_out, write_out
from ffotsmc_cli.cli.common import fail as _fail


def init_command(
    model: str = typer.Argument(
        ..., help="The robot's URDF (or MJCF .xml, MuJoCo only): a path or pybullet_data:<path>."
    ),
    out: Path = typer.Option(
        ..., "--out", help="The config to write (its task beside it, <name>-task.toml)."
    ),
    engine: str | None = typer.Option(
        None, "--engine", help="pybullet | mujoco (default: pybullet for a URDF, mujoco for MJCF)."
    ),
    identify_s: float = typer.Option(
        40.0, "--identify-s", help="Length of each identification pass's excitation (s)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace the config and its task if they exist."),
) -> None:
    """Write a first experiment config for a new arm: its joints, Mo and Co identified on the
    simulated model, a waypoint task inside its limits and gains by a stated rule, each
    choice a comment in the file; then print what to check before a real arm."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.config.experiment import parse_experiment
    from ffotsmc_cli.config.pybullet import PYBULLET_DATA, resolve_urdf
    from ffotsmc_cli.config.robots import known_robot
    from ffotsmc_cli.plants.base import make_plant
    from ffotsmc_cli.robot_model import ModelError, is_mjcf, read_joints
    from ffotsmc_cli.run import init as I
    from ffotsmc_cli.run.identify import IdentificationStopped, identify

    if not (identify_s >= 8.0 and identify_s <= 600.0):
        raise _fail(f"--identify-s: expected 8 ... 600 s, got {identify_s:g}")
    try:
        path = resolve_urdf(model)
    except ValueError as exc:
        raise _fail(f"MODEL: {exc}") from None
    mjcf = is_mjcf(path)
    engine = engine or ("mujoco" if mjcf else "pybullet")
    if engine not in ("pybullet", "mujoco"):
        raise _fail(f"--engine: expected pybullet or mujoco, got {engine!r}")
    if mjcf and engine != "mujoco":
        raise _fail("--engine: an MJCF model runs on mujoco only")
    task = out.with_name(f"{out.stem}-task.toml")
    check_out(out, "--out", force)
    check_out(task, "--out (its task file)", force)
    name = re.sub(r"[^A-Za-z0-9._-]", "-", out.stem) or "my-arm"
    # The model as the config names it: pybullet_data's own name, else relative to the config.
    written = model if model.startswith(PYBULLET_DATA) else os.path.relpath(path, out.resolve().parent)
    key = "model" if mjcf else "urdf"
    try:
        draft = parse_experiment(
            {
                "name": name,
                "plant": {"type": engine, key: path},
                "trajectory": {"type": "constant"},
                "controller": {"type": "pid", "Mo": 1.0, "Co": 0.0},
            }
        )
        plant_cfg = draft.plant
        by_name = {j.name: j for j in read_joints(path)}
        joints = [
            I.Joint(nm, by_name[nm].lower, by_name[nm].upper, by_name[nm].velocity)
            for nm in plant_cfg.actuated_joints
        ]
        robot = known_robot(path)
        title = robot.title if robot else None
        task_text, home, duration = I.waypoint_file(joints, title or Path(path).name)
        plant = make_plant(plant_cfg, 0.002)
        ee_link = plant.end_effector_link
        # The first pass's guess: the model's own inertia at home (rotor included).
        mass = plant.mass_matrix(home)
        guess = [float(mass[j][j]) for j in range(len(joints))]
        plant.close()
        with tempfile.TemporaryDirectory(prefix="ffotsmc-init-") as tmp:
            tmp_task = Path(tmp) / task.name
            tmp_task.write_text(task_text)
            args = dict(
                name=name,
                engine=engine,
                task_file=task.name,
                exp_plant=plant_cfg,
                joints=joints,
                home=home,
                duration=duration,
                ee_link=ee_link,
                title=title,
            )
            draft_text = I.config_text(model=path, mo=guess, co=None, ident_comment=I.GUESS_COMMENT, **args)
            tmp_cfg = Path(tmp) / out.name
            tmp_cfg.write_text(draft_text)
            exp, text = load_experiment(tmp_cfg)
            typer.echo(
                f"{len(joints)} joints: {', '.join(plant_cfg.actuated_joints)}"
                + (
                    f"; locked: {', '.join(plant_cfg.locked_positions)}" if plant_cfg.locked_positions else ""
                ),
                err=True,
            )
            typer.echo(f"identifying Mo, Co on {engine} (3 passes of {identify_s:g} s) ...", err=True)
            result, why = None, ""
            try:
                result = identify(exp, duration_s=identify_s, passes=3, config_text=text)
                bad = [
                    nm
                    for nm, f in zip(result.joint_names, result.fits, strict=True)
                    if f.Mo <= 0 or f.r2 < 0.8
                ]
                if bad:
                    why = f"the fit of {', '.join(bad)} is poor (R^2 < 0.8 or Mo <= 0)"
            except (IdentificationStopped, FloatingPointError) as exc:
                why = f"the excitation failed ({exc})"
            why = " ".join(why.split())
            if why or result is None:
                # The model's own numbers instead: M(q)'s diagonal at the task's mean pose
                # (rotor included) and the drive's viscous friction.
                from ffotsmc_cli.run.identify import mean_pose

                plant = make_plant(plant_cfg, 0.002)
                pose = mean_pose(exp)
                mass = plant.mass_matrix(pose)
                plant.close()
                mo = [float(mass[j][j]) for j in range(len(joints))]
                co = list(plant_cfg.actuator.viscous)
                reason = (
                    f"Not identified: {why[:300]}; the decentralised excitation PID of `ffotsmc "
                    "identify` cannot hold this arm (strongly coupled joints). Instead the"
                )
                comment = "\n".join(
                    [
                        *(f"# {ln}" for ln in textwrap.wrap(reason, 88)),
                        "# model's own numbers: Mo = the diagonal of M(q) at the task's mean pose",
                        f"# [{', '.join(f'{math.degrees(v):.2f}' for v in pose)}] deg (rotor included),",
                        "# Co = the drive's viscous friction (plant.actuator.viscous).",
                    ]
                )
                typer.echo(f"note: {why[:300]}; Mo, Co from the model instead", err=True)
            else:
                snippet = result.toml_snippet(model).replace("`ffotsmc identify ", "`ffotsmc init ")
                comment = "\n".join(ln for ln in snippet.splitlines() if ln.startswith("#"))
                mo = [f.Mo for f in result.fits]
                co = [max(0.0, f.Co) for f in result.fits]
                if any(f.Co < 0 for f in result.fits):
                    comment += (
                        "\n# (A negative Co of the fit, friction the Coulomb term took, is written as 0.)"
                    )

        final = I.config_text(model=written, mo=mo, co=co, ident_comment=comment, **args)
        write_out(task, task_text, "--out", force)
        write_out(out, final, "--out", force)
        load_experiment(out)  # validates as written
    except (ConfigError, ModelError) as exc:
        raise _fail(str(exc)) from None
    except ValueError as exc:
        raise _fail(f"init: {exc}", 1) from None
    if result is not None and not why:
        typer.echo(result.table(), nl=False)
    typer.echo(f"wrote {out} and {task} ({duration:g} s task); run it with `ffotsmc run {out}`")
    typer.echo(I.HARDWARE_CHECKLIST, nl=False)


def register(app: typer.Typer) -> None:
    app.command("init")(init_command)
