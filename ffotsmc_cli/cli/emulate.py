"""``ffotsmc emulate CONFIG``: the emulated robot in the foreground, for a bench demo.

Registered on the main typer app by ``cli.py`` (``register(app)``). The control
loop itself is ``ffotsmc run`` (cli.py), which calls ``rt_loop.run_hardware`` for
``plant.type = "can"``.
"""

from __future__ import annotations


import typer


def register(app: typer.Typer) -> None:
    app.command()(emulate)


def emulate(
    config: str = typer.Argument(..., help='A CAN experiment config (plant.type = "can").'),
    interface: str | None = typer.Option(
        None, "--interface", help="python-can interface (default: plant.interface, with [plant.emulate])."
    ),
    channel: str | None = typer.Option(
        None, "--channel", help="Channel (default: plant.channel, with [plant.emulate])."
    ),
    duration: float | None = typer.Option(
        None, "--duration", help="Stop after this many seconds (default: run until Ctrl-C)."
    ),
) -> None:
    """Play the robot's side of the DBC: take command frames, send encoder frames.

    The simulated arm and the injected faults come from [plant.emulate] (the
    PyBullet iiwa when the config has none). Run the controller against it from
    another terminal with ``ffotsmc run CONFIG`` on a config whose
    [plant.emulate] has ``in_process = false``.

    It sends feedback frames with the drives' IDs, so it refuses to fall back to
    the config's own bus unless the config has [plant.emulate]: a real arm's
    config names the real arm's bus. Give --interface/--channel to choose one.
    """
    from ffotsmc_cli.cli.common import EXIT_RUN_FAILED, fail as _fail, load as _load
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.config.can import CanPlantConfig
    from ffotsmc_cli.plants.can.emulator import Emulator
    from ffotsmc_cli.run.setup import StopFlag

    path, exp, _ = _load(config)
    plant = exp.plant
    if not isinstance(plant, CanPlantConfig):
        raise _fail(
            f'{path}: plant.type: `ffotsmc emulate` needs a CAN config (plant.type = "can"), '
            f"not {plant.type!r}"
        )
    if plant.emulate is None and interface is None and channel is None:
        raise _fail(
            f"{path}: plant.emulate: this config has no [plant.emulate], so its bus "
            f"({plant.interface or 'python-can default'} {plant.channel or ''}) is taken to be a real "
            "arm's, where the emulator's "
            "frames would carry the drives' IDs; add [plant.emulate] or give --interface/--channel"
        )
    if duration is not None and not duration > 0:
        raise _fail(f"--duration: must be > 0 (given: {duration})")
    chan: str | int | None = channel
    if channel is not None and channel.isdigit():
        chan = int(channel)  # python-can numbers some channels (kvaser, vector)
    try:
        em = Emulator.from_config(plant, exp.run.sample_time_s, interface=interface, channel=chan)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    from ffotsmc_cli.plants.can.codec import bus_settings

    try:
        resolved = bus_settings(plant, interface, chan)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    iface, chan = resolved["interface"], resolved["channel"]
    if iface == "virtual":
        typer.echo(
            "note: the virtual bus only reaches this process; for a bench demo use e.g. "
            "--interface socketcan --channel vcan0",
            err=True,
        )
    typer.echo(
        f"emulating {plant.n_joints} joints on {iface} channel {chan} every {em.h * 1e3:g} ms (Ctrl-C stops)",
        err=True,
    )
    try:
        with StopFlag() as stop:
            st = em.run(duration, should_stop=lambda: stop.requested is not None)
    except Exception as exc:  # noqa: BLE001 - e.g. the simulated arm failed: one line, no traceback
        st = em.stats
        st.error = st.error or f"{type(exc).__name__}: {exc}"
    finally:
        em.close()
    typer.echo(
        f"ticks        {st.ticks} ({st.steps} simulated periods, {st.catch_up_steps} caught up, "
        f"{st.slipped_periods} slipped, {st.braked_ticks} braked)"
    )
    typer.echo(f"commands rx  {st.commands_rx}")
    typer.echo(f"feedback tx  {st.feedback_tx} ({st.dropped} dropped, {st.delayed} delayed)")
    if st.bus_off:
        typer.echo("bus-off      yes (injected)")
    if st.error:
        raise _fail(f"emulator stopped: {st.error}", EXIT_RUN_FAILED)
