"""The viewer commands: ``ffotsmc replay LOG.mcap`` (Rerun) and ``ffotsmc info LOG.mcap``.

``cli.py`` calls :func:`register` with its typer app. Every error a user can
cause (a missing, corrupt, non-MCAP or foreign file; no display; a port in use)
is one ``error:`` line on stderr and exit code 2, as in ``cli.py``.
"""

from __future__ import annotations

from pathlib import Path
import typer

from ffotsmc_cli.cli.common import fail as _fail


def _read(log: Path):  # noqa: ANN202 - RunLog, imported late to keep `ffotsmc --help` fast
    from ffotsmc_cli.logs import LogError, read_log

    try:
        return read_log(log)
    except LogError as exc:
        raise _fail(str(exc)) from None


def _warn_truncated(run) -> None:  # noqa: ANN001
    if run.truncated:
        typer.echo(
            f"warning: {run.path} is truncated ({run.truncation}); "
            f"using the {run.samples} samples of its complete chunks",
            err=True,
        )


def register(app: typer.Typer) -> None:
    """Add ``info`` and ``replay`` to the ``ffotsmc`` app."""

    @app.command()
    def info(
        log: Path = typer.Argument(..., help="A run log (.mcap) written by ffotsmc run."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
        config: bool = typer.Option(False, "--config", help="Print the attached config.toml instead."),
        export_can: Path | None = typer.Option(
            None, "--export-can", help="CAN runs: write /can/frames to this .asc or .blf file."
        ),
    ) -> None:
        """Config, variant, version, samples, topics, timing, MAE and how the run ended."""
        from ffotsmc_cli.analysis.info import info_json, render_info, summarize

        run = _read(log)
        if export_can is not None:
            from ffotsmc_cli.logs.can_frames import export_can as _export

            try:
                count = _export(log, export_can)
            except ValueError as exc:
                raise _fail(str(exc)) from None
            typer.echo(f"wrote {count} frames to {export_can}")
            return
        if config:
            if run.config_text is None:
                raise _fail(f"{log}: no config.toml attachment in this log")
            typer.echo(run.config_text, nl=not run.config_text.endswith("\n"))
            return
        if as_json:
            typer.echo(info_json(run), nl=False)
        else:
            typer.echo(render_info(summarize(run)), nl=False)
        _warn_truncated(run)

    @app.command()
    def replay(
        log: Path = typer.Argument(..., help="A run log (.mcap) written by ffotsmc run."),
        save: Path | None = typer.Option(None, "--save", help="Write the replay to this .rrd file."),
        serve: bool = typer.Option(
            False, "--serve", help="Serve a web viewer on 127.0.0.1 (only) until Ctrl-C."
        ),
        connect: str | None = typer.Option(
            None,
            "--connect",
            help="Send to a running viewer/server: PORT, HOST:PORT or rerun+http://.../proxy.",
        ),
        spawn: bool | None = typer.Option(
            None,
            "--spawn/--no-spawn",
            help="Open the native viewer (default: when no other sink is chosen and there is a display).",
        ),
        web_port: int = typer.Option(9090, "--web-port", help="--serve: HTTP port of the web viewer."),
        grpc_port: int = typer.Option(9876, "--grpc-port", help="--serve/spawn: gRPC port of the viewer."),
    ) -> None:
        """Show a run in Rerun: the arm in 3D, x vs x_d, e, s, psi_hat, tau per joint, loop timing."""
        from ffotsmc_cli.viewer.replay import LocalWebServer, ReplayError, has_display, replay as do_replay

        if save is not None and save.suffix != ".rrd":
            raise _fail(f"--save: expected a .rrd file name, got {save}")
        run = _read(log)
        others = save is not None or serve or connect is not None
        if spawn is None:
            spawn = not others
        if spawn and not has_display():
            hint = "" if others else "; use --save FILE.rrd, --serve or --connect ADDR"
            raise _fail(f"no display to open the Rerun viewer on (DISPLAY is not set){hint}")
        _warn_truncated(run)
        server = LocalWebServer(grpc_port, web_port) if serve else None
        try:
            if server is not None:
                server.start()
            summary = do_replay(
                run, save=save, connect=connect, server=server, spawn=spawn, spawn_port=grpc_port
            )
        except ReplayError as exc:
            if server is not None:
                server.stop()
            raise _fail(str(exc)) from None
        except OSError as exc:
            if server is not None:
                server.stop()
            raise _fail(f"replay: {exc}") from None
        what = f"{summary.samples} ticks x {summary.joints} joints"
        what += f", 3D arm {summary.robot}" if summary.robot else ""
        typer.echo(f"replayed {what} in {summary.seconds:.2f} s", err=False)
        for note in summary.notes:
            typer.echo(f"note: {note}", err=True)
        if save is not None:
            typer.echo(f"wrote {save}")
        if server is not None:
            typer.echo(f"web viewer: {server.web_url}  (127.0.0.1 only; Ctrl-C to stop)")
            _serve_until_stopped(server)


def _serve_until_stopped(server) -> None:  # noqa: ANN001
    """Wait for the server; Ctrl-C or SIGTERM stops it (and this command) cleanly."""
    import signal

    def on_term(signum, frame) -> None:  # noqa: ANN001
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        server.stop()
