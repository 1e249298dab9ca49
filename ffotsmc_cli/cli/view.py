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
        web_port: int = typer.Option(
            9090, "--web-port", min=1, max=65535, help="--serve: HTTP port of the web viewer."
        ),
        grpc_port: int = typer.Option(
            9876, "--grpc-port", min=1, max=65535, help="--serve/spawn: gRPC port of the viewer."
        ),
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


# --- the live view options of `run` and `compare` ---------------------------------------
# One block of options shared by both commands (the replay's words where they mean
# the same); cli/app.py puts them in the commands' signatures.

LIVE_SPAWN = typer.Option(
    False, "--spawn", help="Watch live: open the native Rerun viewer (needs a display)."
)
LIVE_CONNECT = typer.Option(
    None,
    "--connect",
    help="Watch live in a running Rerun viewer/server: PORT, HOST:PORT or rerun+http://.../proxy.",
)
LIVE_SERVE = typer.Option(
    False,
    "--serve",
    help="Watch live in a web viewer served on 127.0.0.1 (only); kept up after the run until Ctrl-C.",
)
LIVE_SAVE = typer.Option(
    None, "--save", help="Record the live view to this .rrd file (compare: one per variant)."
)
LIVE_RATE = typer.Option(50.0, "--view-rate", help="Live view: ticks sent per second (Hz).")
LIVE_FOXGLOVE = typer.Option(
    False, "--foxglove", help="Watch live in Foxglove: a WebSocket server on 127.0.0.1 (run only)."
)
# Ports from 1 to 65535: 0 would let the system choose one that nobody is told.
LIVE_FOXGLOVE_PORT = typer.Option(
    8765, "--foxglove-port", min=1, max=65535, help="--foxglove: port of the WebSocket server."
)
LIVE_GRPC_PORT = typer.Option(
    9876, "--grpc-port", min=1, max=65535, help="--serve/--spawn: gRPC port of the viewer."
)
LIVE_WEB_PORT = typer.Option(
    9090, "--web-port", min=1, max=65535, help="--serve: HTTP port of the web viewer."
)


def check_bindable(port: int, option: str) -> None:
    """One line and exit 2 unless a server can listen on 127.0.0.1:``port`` now (in
    use, or refused by the system), so that no run starts for a view that cannot open."""
    import socket

    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            raise _fail(f"{option}: port {port} on 127.0.0.1 is already in use")
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            why = exc.strerror or exc
            raise _fail(f"{option}: cannot listen on port {port} of 127.0.0.1: {why}") from None


class LiveSetup:
    """What the live-view options started: the spec for the runs, the web server."""

    def __init__(self, spec, server) -> None:  # noqa: ANN001
        self.spec, self.server = spec, server

    @property
    def active(self) -> bool:
        """Whether any live-view option was given."""
        return self.spec is not None or self.server is not None

    def serve_until_stopped(self) -> None:
        """With --serve: keep the web viewer up for the finished run until Ctrl-C."""
        if self.server is not None:
            typer.echo(f"web viewer: {self.server.web_url}  (127.0.0.1 only; Ctrl-C to stop)")
            _serve_until_stopped(self.server)

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()

    def call(self, fn, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN201
        """``fn(*args, view=spec, **kwargs)``; the web server is stopped if it raises."""
        try:
            return fn(*args, view=self.spec, **kwargs)
        except BaseException:
            self.stop()
            raise


def live_setup(
    spawn: bool,
    connect: str | None,
    serve: bool,
    save: Path | None,
    rate_hz: float,
    grpc_port: int,
    web_port: int,
    foxglove: bool = False,
    foxglove_port: int = 8765,
) -> LiveSetup:
    """Check the live-view options and start what they ask for (a viewer, a web server)
    before the run; one ``error:`` line and exit 2 for a bad one. Run through
    :meth:`LiveSetup.call`, so that the server stops if the run raises; it also dies
    with this process (``LocalWebServer``)."""
    from ffotsmc_cli.viewer.live import LiveViewSpec
    from ffotsmc_cli.viewer.replay import (
        LocalWebServer,
        ReplayError,
        check_reachable,
        grpc_url,
        has_display,
        rerun_executable,
    )

    if not (spawn or connect is not None or serve or save is not None or foxglove):
        return LiveSetup(None, None)
    if foxglove:
        check_bindable(foxglove_port, "--foxglove-port")
    if serve:
        check_bindable(grpc_port, "--grpc-port")
        check_bindable(web_port, "--web-port")
    if save is not None and save.suffix != ".rrd":
        raise _fail(f"--save: expected a .rrd file name, got {save}")
    if not rate_hz > 0:
        raise _fail(f"--view-rate: expected a rate above 0 Hz, got {rate_hz:g}")
    if spawn and serve:
        raise _fail("--spawn and --serve: choose one viewer (or --connect the other)")
    if spawn and not has_display():
        raise _fail(
            "--spawn: no display to open the Rerun viewer on (DISPLAY is not set); use --serve or --save"
        )
    urls: list[str] = []
    server = None
    try:
        if connect is not None:
            url = grpc_url(connect)
            check_reachable(url)
            urls.append(url)
        if serve:
            server = LocalWebServer(grpc_port, web_port)
            server.start()
            urls.append(server.grpc_url)
        if spawn:
            import rerun as rr

            # A recording to ask with: rr.spawn does nothing where no recording is enabled.
            rec = rr.RecordingStream("ffotsmc")
            rr.spawn(port=grpc_port, connect=False, executable_path=rerun_executable(), recording=rec)
            urls.append(f"rerun+http://127.0.0.1:{grpc_port}/proxy")
    except ReplayError as exc:
        if server is not None:
            server.stop()
        raise _fail(str(exc)) from None
    if foxglove:
        typer.echo(
            f"foxglove: ws://127.0.0.1:{foxglove_port} (Foxglove: Open connection, Foxglove WebSocket)"
        )
    spec = LiveViewSpec(
        connect=tuple(dict.fromkeys(urls)),
        save=save,
        rate_hz=rate_hz,
        foxglove_port=foxglove_port if foxglove else None,
    )
    return LiveSetup(spec, server)
