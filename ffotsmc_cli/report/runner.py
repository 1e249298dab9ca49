"""Run the steps of a reproduction, one ``ffotsmc`` process each, and keep the report current.

Each step is the command line itself (``python -m ffotsmc_cli.cli ...`` with this
interpreter), started in the report's folder in a process group of its own, its
output saved under ``sources/`` (``<section>-<n>.stdout`` and ``.stderr``). Progress
is one line per step on stderr, and the step's own progress (compare's bar, sweep's,
tune's per-trial lines) goes to the terminal when stderr is one.

Stopping: SIGINT or SIGTERM to ``reproduce`` is passed on once, as SIGINT, to the
running step (a step in its own process group gets no second signal from the
terminal, so a compare closes its logs and its workers as on a single Ctrl-C), whose
partial output is kept; no further step starts, and the report says which steps ran,
which was stopped and which never started (``reproduce`` exits 130, 143 after
SIGTERM). The report is rewritten after every step, so even a reproduction that is
killed leaves the report of the steps before.
A step's process is asked to die with ``reproduce`` (PR_SET_PDEATHSIG on Linux).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from ffotsmc_cli.report.context import sha256_file, this_machine
from ffotsmc_cli.report.plan import FIGURES, LOGS, RESULTS, SOURCES, TABLES, TUNE, SectionPlan
from ffotsmc_cli.report.render import write_report
from ffotsmc_cli.report.sections import Block, Report, Section, Step, split_output

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> Callable[[], None] | None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None

    def arm() -> None:  # runs in the child between fork and exec: no Python objects made
        prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)

    return arm


class _Stop:
    """The first SIGINT or SIGTERM: remembered, and passed on to the running step once."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.child: subprocess.Popen | None = None
        self._old: dict[int, object] = {}
        self._sent_to: int | None = None

    def __enter__(self) -> _Stop:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]

    def _handle(self, signum: int, frame: object) -> None:
        if self.signal is not None:
            return
        self.signal = signum
        self.forward()

    def forward(self) -> None:
        """SIGINT to the running step, once per step."""
        child = self.child
        if child is None or child.pid == self._sent_to or child.poll() is not None:
            return
        self._sent_to = child.pid
        with contextlib.suppress(ProcessLookupError):
            child.send_signal(signal.SIGINT)


#: The command of a step made from the files of the steps before it, until they have run.
_LATER = "(its command names the logs of the step before)"


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def shown_command(argv: list[str]) -> str:
    return "ffotsmc " + " ".join(shlex.quote(a) for a in argv)


def reproduce(
    plans: list[SectionPlan],
    folder: Path,
    *,
    quick: bool,
    command: str,
    step_timeout_s: float | None = None,
) -> Report:
    """Run ``plans`` into ``folder`` (created; must be empty or new) and write the report.

    Returns the report; its ``ending`` says whether every step ran, some failed, or a
    signal stopped it (``Report.ending`` starts with ``interrupted``).
    """
    for sub in (TABLES, FIGURES, LOGS, RESULTS, TUNE, SOURCES):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    machine = this_machine()
    rep = Report(
        title="FFOTSMCSPO reproduction: Wang et al. 2020, the paper's evaluation"
        + (" (quick)" if quick else ""),
        machine=machine,
        quick=quick,
        started_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        command=command,
        ending="running",
    )
    for plan in plans:
        for rel, text in plan.sources.items():
            (folder / rel).write_text(text, encoding="utf-8")
        configs = [(c, sha256_file(folder / c)) for c in plan.configs]
        sec = Section(plan.key, plan.title, quick=plan.quick, configs=configs, about=plan.about)
        sec.steps = [
            Step(command=shown_command(sp.argv) if isinstance(sp.argv, list) else _LATER) for sp in plan.steps
        ]
        rep.sections.append(sec)
    write_report(rep, folder)  # the plan, before anything runs
    total = sum(len(p.steps) for p in plans)
    t0 = time.monotonic()
    n = 0
    failures = 0
    arm = _die_with_parent()
    with _Stop() as stop:
        for plan, sec in zip(plans, rep.sections, strict=True):
            for i, (sp, step) in enumerate(zip(plan.steps, sec.steps, strict=True)):
                n += 1
                if stop.signal is not None:
                    continue
                argv = sp.argv(folder) if callable(sp.argv) else sp.argv
                if isinstance(argv, str):  # nothing to run, and why
                    step.blocks = [Block("text", f"not run: {argv}\n")]
                    continue
                step.command = shown_command(argv)
                _say(f"[{n}/{total}] {time.monotonic() - t0:6.0f} s  {step.command}")
                base = f"{SOURCES}/{sec.key}-{i + 1}"
                code, wall = _run_step(argv, folder, base, stop, arm, step_timeout_s)
                step.exit_code, step.wall_s = code, wall
                if stop.signal is not None:
                    step.status = "interrupted"
                elif code == 0:
                    step.status = "done"
                else:
                    step.status = "failed"
                    failures += 1
                _collect(step, sp, folder, base)
                _say(f"        {step.status} (exit {code}) in {wall:.1f} s")
                rep.wall_s = time.monotonic() - t0
                write_report(rep, folder)
        if stop.signal is not None:
            rep.ending = f"interrupted by {signal.Signals(stop.signal).name}: later steps not run"
        elif failures:
            rep.ending = f"completed with {failures} failed step{'s' if failures > 1 else ''}"
        else:
            rep.ending = "completed"
        rep.wall_s = time.monotonic() - t0
        write_report(rep, folder)
    return rep


def _run_step(
    argv: list[str],
    folder: Path,
    base: str,
    stop: _Stop,
    arm: Callable[[], None] | None,
    timeout_s: float | None,
) -> tuple[int, float]:
    """Run ``ffotsmc argv`` in ``folder``; (exit code, wall time)."""
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    out_path, err_path = folder / f"{base}.stdout", folder / f"{base}.stderr"
    to_terminal = sys.stderr.isatty()
    t = time.monotonic()
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        child = subprocess.Popen(
            [sys.executable, "-m", "ffotsmc_cli.cli", *argv],
            cwd=folder,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=None if to_terminal else err,
            env=env,
            process_group=0,
            preexec_fn=arm,  # noqa: PLW1509 - arm() only calls prctl
        )
        stop.child = child
        if stop.signal is not None:  # the stop came while the process was being started
            stop.forward()
        try:
            code = child.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            child.send_signal(signal.SIGINT)
            try:
                code = child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()
                code = child.wait()
        finally:
            stop.child = None
    if to_terminal:
        err_path.write_text("(shown on the terminal)\n")
    return code, time.monotonic() - t


def _readme_check(command: str, output: str) -> str:
    """Whether the step's table is the README's table of ``command``, byte for byte."""
    from ffotsmc_cli.report.readme import ReadmeError, marked_tables
    from ffotsmc_cli.report.sections import table_lines

    readme = Path(__file__).resolve().parents[2] / "README.md"
    try:
        found = [t for t in marked_tables(readme.read_text(encoding="utf-8")) if t.command == command]
    except OSError:
        return "README check: no README.md beside this installation\n"
    except ReadmeError as exc:
        return f"README check: README.md: {exc}\n"
    if not found:
        return ""  # the README publishes no table of this command
    t = found[0]
    if table_lines(output) == t.lines:
        return f"README check: this table is the README's (README.md line {t.line_no}), byte for byte\n"
    return (
        f"README check: this table DIFFERS from the README's (README.md line {t.line_no}, "
        f"made by `{command}`)\n"
    )


def _collect(step: Step, sp, folder: Path, base: str) -> None:  # noqa: ANN001 - a StepPlan
    """The step's output blocks: its --out file's tables and text, or what it printed;
    then its figures; and the files it wrote."""
    text = ""
    if sp.out and (folder / sp.out).is_file():
        text = (folder / sp.out).read_text(encoding="utf-8", errors="replace")
        printed = (folder / f"{base}.stdout").read_text(encoding="utf-8", errors="replace")
        # The tool's own markdown (a --format markdown file): its text is markdown too.
        written = split_output(text)
        if sp.out.endswith(".md"):
            for b in written:
                b.kind = "markdown" if b.kind == "text" else b.kind
        step.blocks = written + [b for b in split_output(printed) if b.kind == "text" and b.content.strip()]
    else:
        printed = (folder / f"{base}.stdout").read_text(encoding="utf-8", errors="replace")
        step.blocks = split_output(printed)
    if step.status != "done":
        err = (folder / f"{base}.stderr").read_text(encoding="utf-8", errors="replace").strip()
        if err and err != "(shown on the terminal)":
            step.blocks.append(
                Block("text", "stderr (last lines):\n" + "\n".join(err.splitlines()[-10:]) + "\n")
            )
    said = _readme_check(sp.readme, text) if sp.readme and text and step.status == "done" else ""
    if said:
        step.blocks.append(Block("text", said))
    for fig in sp.figures:
        if (folder / fig).is_file():
            step.blocks.append(Block("figure", fig, caption=f"{fig} ({step.command.split(' ')[1]})"))
    step.files = [f for f in sp.files if (folder / f).exists()] + [f"{base}.stdout", f"{base}.stderr"]
