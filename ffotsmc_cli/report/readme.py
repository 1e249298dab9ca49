"""The README's tool-made tables, found by their markers and checked against the tool.

A table the tool printed is fenced in the README by two HTML comments (invisible on
the rendered page)::

    <!-- table: ffotsmc compare configs/siso/paper-fig3.toml --format markdown; check: run -->
    |  | unit | FFOTSMCSPO | ...
    <!-- /table -->

The first names the command that printed the table and how it is checked:

* ``check: run``: the command is run (from the repository's root, with
  ``--log-dir`` added to a command that writes logs so that they go elsewhere, and
  shell globs expanded) and
  the first table it prints must equal the README's, byte for byte. For tables
  whose runs fit a test's time;
* ``check: PATH``: a sources file (``docs/sources/*.md``) holds the command's whole
  output as it was recorded, after a header naming the same command, the commit,
  the machine and the wall time (:func:`record` writes one); the README's table
  must equal the first table in it, byte for byte. For tables whose runs are too
  long for a test: republishing such a table means recording its sources file
  again (``python -m ffotsmc_cli.report.readme record SOURCES -- COMMAND``) and
  pasting its table.

Either way the command must also be written in the README's text above the table
(with or without its ``--format markdown``), so a reader sees what made it.
``python -m ffotsmc_cli.report.readme check [README.md]`` checks every marker.
"""

from __future__ import annotations

import glob
import re
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from ffotsmc_cli.report.sections import table_lines

_OPEN = re.compile(r"^<!-- table: (?P<command>ffotsmc .+?); check: (?P<check>\S+) -->$")
_CLOSE = "<!-- /table -->"
_SOURCE_COMMAND = re.compile(r"^<!-- command: (?P<command>ffotsmc .+) -->$")


@dataclass
class MarkedTable:
    command: str
    check: str
    #: The README's table, line by line, exactly.
    lines: list[str]
    #: 1-based line number of the opening marker.
    line_no: int
    #: The README's text before the marker.
    before: str


class ReadmeError(ValueError):
    """A marker the check cannot follow; one line."""


def marked_tables(text: str) -> list[MarkedTable]:
    """Every marked table of ``text`` (a README), in order."""
    out: list[MarkedTable] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = _OPEN.match(lines[i])
        if lines[i].startswith("<!-- table:") and m is None:
            raise ReadmeError(
                f"line {i + 1}: a table marker is '<!-- table: ffotsmc ...; check: run|PATH -->'"
            )
        if m is None:
            i += 1
            continue
        try:
            end = lines.index(_CLOSE, i + 1)
        except ValueError:
            raise ReadmeError(f"line {i + 1}: the table marker has no closing {_CLOSE}") from None
        body = lines[i + 1 : end]
        out.append(MarkedTable(m["command"], m["check"], body, i + 1, "\n".join(lines[:i])))
        i = end + 1
    return out


def command_argv(command: str, root: Path) -> list[str]:
    """The arguments after ``ffotsmc`` of a marker's command, globs expanded in ``root``."""
    words = shlex.split(command)
    if not words or words[0] != "ffotsmc":
        raise ReadmeError(f"{command!r}: not an ffotsmc command")
    out = []
    for w in words[1:]:
        if any(c in w for c in "*?["):
            found = sorted(glob.glob(w, root_dir=root))
            if not found:
                raise ReadmeError(f"{command!r}: {w} matches no file")
            out += found
        else:
            out.append(w)
    return out


#: Commands that write run logs, and so take ``--log-dir``; the others (``tune-budget``)
#: only read.
LOGGING_COMMANDS = ("run", "compare")


def run_command(command: str, root: Path, log_dir: Path) -> tuple[str, float]:
    """(what the command prints on stdout, wall time), run from ``root`` with this
    interpreter (and ``--log-dir log_dir`` for a command that writes logs);
    ReadmeError (with its stderr) if it fails."""
    argv = command_argv(command, root)
    logs = ["--log-dir", str(log_dir)] if argv and argv[0] in LOGGING_COMMANDS else []
    t = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *argv, *logs],
        cwd=root,
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    wall = time.monotonic() - t
    if proc.returncode != 0:
        raise ReadmeError(f"{command}: exit {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return proc.stdout, wall


def _without_log_notes(text: str) -> str:
    """The output without its ``note: logs: FOLDER`` line (a folder of the machine that ran it)."""
    return "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith("note: logs: "))


def source_command(text: str) -> str | None:
    first = text.splitlines()[0] if text else ""
    m = _SOURCE_COMMAND.match(first)
    return m["command"] if m else None


def record(command: str, path: Path, root: Path) -> Path:
    """Run ``command`` and write its sources file ``path``: the command, where and when
    it ran, then its output (without the line naming its log folder)."""
    from ffotsmc_cli.report.context import this_machine

    m = this_machine()  # the checkout as the command starts: the code that makes the table
    with tempfile.TemporaryDirectory(prefix="ffotsmc-record-") as logs:
        out, wall = run_command(command, root, Path(logs))
    header = (
        f"<!-- command: {command} -->\n"
        f"<!-- recorded {datetime.now(UTC).strftime('%Y-%m-%d')} at commit {m.commit}, on {m.cpu} "
        f"({m.cores} cores), {wall:.1f} s wall; the output follows, less its 'note: logs:' line -->\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + _without_log_notes(out), encoding="utf-8")
    return path


def check_table(t: MarkedTable, root: Path, log_dir: Path) -> list[str]:
    """What is wrong with one marked table ([] when it is the tool's output)."""
    problems = []
    plain = t.command.removesuffix(" --format markdown")
    if plain not in t.before:
        problems.append(f"line {t.line_no}: the command {plain!r} is not written above the table")
    if not t.lines or not all(ln.startswith("|") for ln in t.lines):
        problems.append(f"line {t.line_no}: between the markers there must be a markdown table, only")
    if t.check == "run":
        out, _ = run_command(t.command, root, log_dir)
    else:
        src = root / t.check
        try:
            out = src.read_text(encoding="utf-8")
        except OSError as exc:
            return problems + [f"line {t.line_no}: sources file {t.check}: {exc.strerror or exc}"]
        if source_command(out) != t.command:
            problems.append(f"line {t.line_no}: {t.check} records {source_command(out)!r}, not {t.command!r}")
    made = table_lines(out)
    if made != t.lines:
        diff = [f"  README: {a}\n  tool:   {b}" for a, b in zip(t.lines, made, strict=False) if a != b]
        where = "its output" if t.check == "run" else t.check
        problems.append(
            f"line {t.line_no}: the table differs from {where} ({len(t.lines)} and {len(made)} lines)"
            + ("\n" + "\n".join(diff[:5]) if diff else "")
        )
    return problems


def main(args: list[str]) -> int:
    root = Path.cwd()
    if args[:1] == ["record"] and "--" in args:
        sep = args.index("--")
        path = Path(args[1])
        print(record(shlex.join(args[sep + 1 :]), path, root))
        return 0
    if args[:1] == ["check"]:
        readme = Path(args[1]) if len(args) > 1 else root / "README.md"
        bad = 0
        with tempfile.TemporaryDirectory(prefix="ffotsmc-readme-") as logs:
            for t in marked_tables(readme.read_text(encoding="utf-8")):
                problems = check_table(t, readme.parent, Path(logs))
                print(f"{'ok' if not problems else 'DIFFERS'}: line {t.line_no}: {t.command} ({t.check})")
                for p in problems:
                    print(p)
                bad += bool(problems)
        return 1 if bad else 0
    print(
        "usage: python -m ffotsmc_cli.report.readme check [README.md]\n"
        "       python -m ffotsmc_cli.report.readme record SOURCES.md -- ffotsmc COMMAND...",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
