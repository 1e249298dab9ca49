"""What a report is made of: sections of steps, each step one ``ffotsmc`` command and what it printed.

A :class:`Section` is one result of the evaluation (the SISO table and Fig. 3, Table 2
on one engine, one sweep, one tuning) with where it came from: the configs and their
hashes, the commit and machine, whether it is a ``--quick`` run and what that
shortened. Its :class:`Step` s are the commands that made it, in order, each with its
exit code, wall time and output :class:`Block` s (tables, text, figures), so that a
renderer can put every table and figure right after the command that made it.
The whole report round-trips through JSON (``sources/manifest.json``), so
``ffotsmc report DIR`` can render a reproduction again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ffotsmc_cli.report.context import Machine

#: A step's end: it ran and exited 0; exited non-zero; was stopped; never started.
STATUSES = ("done", "failed", "interrupted", "not run")


@dataclass
class Block:
    """A piece of a step's output: ``table`` (the tool's markdown table), ``text``
    (lines as printed), ``markdown`` (the tool's markdown text around its tables:
    headings, bold lines) or ``figure`` (a PNG, its path relative to the report)."""

    kind: str
    content: str
    caption: str = ""


@dataclass
class Step:
    command: str
    status: str = "not run"
    exit_code: int | None = None
    wall_s: float | None = None
    blocks: list[Block] = field(default_factory=list)
    #: Files the step wrote, relative to the report's folder.
    files: list[str] = field(default_factory=list)


@dataclass
class Section:
    key: str
    title: str
    steps: list[Step] = field(default_factory=list)
    #: What ``--quick`` shortened here ("" for a full-budget section).
    quick: str = ""
    #: (config or sweep file as the command names it, sha256 prefix of its bytes).
    configs: list[tuple[str, str]] = field(default_factory=list)
    #: The machine and commit of this section when they are not the report's (a log's).
    machine: Machine | None = None
    #: Sentences under the title: what the section shows and how it compares to the paper.
    about: str = ""

    @property
    def status(self) -> str:
        states = [s.status for s in self.steps]
        for s in ("interrupted", "failed"):
            if s in states:
                return s
        if states and all(s == "not run" for s in states):
            return "not run"
        return "done" if all(s == "done" for s in states) else "partial"

    @property
    def wall_s(self) -> float:
        return sum(s.wall_s or 0.0 for s in self.steps)


@dataclass
class Report:
    title: str
    machine: Machine
    sections: list[Section] = field(default_factory=list)
    quick: bool = False
    started_utc: str = ""
    #: How the whole run ended, in words ("completed", "interrupted by SIGINT", ...).
    ending: str = ""
    wall_s: float = 0.0
    #: The command that made the whole report.
    command: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "title": self.title,
            "machine": self.machine.to_json(),
            "quick": self.quick,
            "started_utc": self.started_utc,
            "ending": self.ending,
            "wall_s": self.wall_s,
            "command": self.command,
            "sections": [
                {
                    "key": s.key,
                    "title": s.title,
                    "quick": s.quick,
                    "about": s.about,
                    "configs": [list(c) for c in s.configs],
                    "machine": s.machine.to_json() if s.machine else None,
                    "steps": [
                        {
                            "command": st.command,
                            "status": st.status,
                            "exit_code": st.exit_code,
                            "wall_s": st.wall_s,
                            "files": st.files,
                            "blocks": [
                                {"kind": b.kind, "content": b.content, "caption": b.caption}
                                for b in st.blocks
                            ],
                        }
                        for st in s.steps
                    ],
                }
                for s in self.sections
            ],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Report:
        rep = cls(
            title=str(d["title"]),
            machine=Machine.from_json(d["machine"]),
            quick=bool(d.get("quick")),
            started_utc=str(d.get("started_utc", "")),
            ending=str(d.get("ending", "")),
            wall_s=float(d.get("wall_s", 0.0)),
            command=str(d.get("command", "")),
        )
        for s in d["sections"]:
            sec = Section(
                key=str(s["key"]),
                title=str(s["title"]),
                quick=str(s.get("quick", "")),
                about=str(s.get("about", "")),
                configs=[(str(a), str(b)) for a, b in s.get("configs", [])],
                machine=Machine.from_json(s["machine"]) if s.get("machine") else None,
            )
            for st in s["steps"]:
                sec.steps.append(
                    Step(
                        command=str(st["command"]),
                        status=str(st["status"]),
                        exit_code=st.get("exit_code"),
                        wall_s=st.get("wall_s"),
                        files=[str(f) for f in st.get("files", [])],
                        blocks=[
                            Block(str(b["kind"]), str(b["content"]), str(b.get("caption", "")))
                            for b in st.get("blocks", [])
                        ],
                    )
                )
            rep.sections.append(sec)
        return rep


def split_output(text: str) -> list[Block]:
    """A command's printed output as blocks: each run of ``|`` lines is a table, the
    lines between are text (blank runs dropped)."""
    blocks: list[Block] = []
    kind, lines = "", []

    def flush() -> None:
        body = "\n".join(lines).strip("\n")
        if body.strip():
            blocks.append(Block(kind, body + "\n"))

    for line in text.splitlines():
        k = "table" if line.startswith("|") else "text"
        if k != kind:
            flush()
            kind, lines = k, []
        lines.append(line)
    flush()
    return blocks


def table_lines(text: str) -> list[str]:
    """The lines of the first markdown table in ``text`` (a tool's output), exactly."""
    for block in split_output(text):
        if block.kind == "table":
            return block.content.splitlines()
    return []
