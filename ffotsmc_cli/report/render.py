"""``report.md`` and ``report.html`` of a :class:`~ffotsmc_cli.report.sections.Report`.

The HTML is one file that needs nothing else to be read: the style sheet is inline,
every figure is a ``data:image/png;base64`` image, there is no script and no
reference to anything on a network (``tests/test_report_html.py`` parses it and
checks). The markdown beside it links the same figures as files. In both, each
step's command comes before the tables and figures it made, and every table of a
``--quick`` run says so in its caption.

Both files are written to a temporary name and renamed, so a reader (or a second
Ctrl-C) never sees half a report.
"""

from __future__ import annotations

import base64
import html
import os
import re
from pathlib import Path

from ffotsmc_cli.report.sections import Block, Report, Section, Step

_STYLE = """
body { font-family: sans-serif; max-width: 78em; margin: 2em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; }
pre { background: #f6f6f6; padding: 0.5em; overflow-x: auto; font-size: 0.85em; }
pre.command { background: #eef3fb; border-left: 3px solid #4a78c2;
  white-space: pre-wrap; word-break: break-all; }
table { border-collapse: collapse; margin: 0.5em 0 1em 0; font-size: 0.85em;
  display: block; overflow-x: auto; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
caption { caption-side: top; text-align: left; font-style: italic; padding-bottom: 0.2em; }
.quick { color: #a33; font-weight: bold; }
.meta { font-size: 0.85em; color: #555; }
.status-failed, .status-interrupted, .status-not-run { color: #a33; font-weight: bold; }
img { max-width: 100%; border: 1px solid #ddd; }
"""


def _quick_caption(section: Section) -> str:
    return f"quick run (--quick): {section.quick}" if section.quick else ""


# --- markdown -----------------------------------------------------------------------------------


def render_markdown(rep: Report) -> str:
    out = [f"# {rep.title}", ""]
    out += _summary_lines(rep, md=True)
    for sec in rep.sections:
        out += ["", f"## {sec.title}", ""]
        if sec.quick:
            out += [f"**{_quick_caption(sec)}**", ""]
        if sec.about:
            out += [sec.about, ""]
        out += [f"- {line}" for line in _section_meta(rep, sec)]
        for step in sec.steps:
            out += ["", "```", f"$ {step.command}", "```", "", _step_line(step)]
            for block in step.blocks:
                out.append("")
                if block.kind == "table":
                    if sec.quick:
                        out += [f"*{_quick_caption(sec)}*", ""]
                    out.append(block.content.rstrip("\n"))
                elif block.kind == "figure":
                    out.append(f"![{block.caption or Path(block.content).name}]({block.content})")
                    if sec.quick:
                        out += ["", f"*{_quick_caption(sec)}*"]
                elif block.kind == "markdown":
                    out += _markdown_lines(block.content)
                else:
                    out += ["```", block.content.rstrip("\n"), "```"]
            if step.files:
                out += ["", "Files: " + ", ".join(f"[{f}]({f})" for f in step.files)]
    return "\n".join(out) + "\n"


def _markdown_lines(text: str) -> list[str]:
    """The tool's markdown text inside a section: headings two levels down, one
    paragraph per line."""
    out: list[str] = []
    for line in text.splitlines():
        if not line.strip():
            continue
        out += ["##" + line if line.startswith("#") else line, ""]
    return out[:-1]


def _markdown_html(text: str) -> str:
    """The same as HTML: ``#`` lines as headings, ``**bold**`` and ```code```."""
    parts = []
    for line in text.splitlines():
        if not line.strip():
            continue
        level = len(line) - len(line.lstrip("#"))
        body = html.escape(line.lstrip("#").strip())
        body = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", body)
        body = re.sub(r"`(.+?)`", r"<code>\1</code>", body)
        if level:
            h = min(6, level + 2)
            parts.append(f"<h{h}>{body}</h{h}>")
        else:
            parts.append(f"<p>{body}</p>")
    return "\n".join(parts)


def _summary_lines(rep: Report, md: bool) -> list[str]:
    m = rep.machine
    lines = [
        f"Made by `{rep.command}`" if md else f"Made by {rep.command}",
        f"Started {rep.started_utc} (UTC); {rep.ending}; wall time {rep.wall_s:.1f} s.",
        f"Commit: {m.commit}",
        f"Machine: {m.line()}",
    ]
    if rep.quick:
        lines.append(
            "QUICK RUN (--quick): small budgets and short runs, for checking that everything "
            "works; the numbers are not the paper's evaluation. Every table says what was shortened."
        )
    counts: dict[str, int] = {}
    for sec in rep.sections:
        counts[sec.status] = counts.get(sec.status, 0) + 1
    lines.append("Sections: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    return [f"- {ln}" for ln in lines] if md else lines


def _section_meta(rep: Report, sec: Section) -> list[str]:
    m = sec.machine or rep.machine
    lines = []
    if sec.configs:
        lines.append("Config: " + "; ".join(f"{p} (sha256 {h})" for p, h in sec.configs))
    lines.append(f"Commit: {m.commit}")
    lines.append(f"Machine: {m.line()}")
    lines.append(f"Wall time: {sec.wall_s:.1f} s; status: {sec.status}")
    return lines


def _step_line(step: Step) -> str:
    wall = f"{step.wall_s:.1f} s" if step.wall_s is not None else "-"
    code = f", exit {step.exit_code}" if step.exit_code is not None else ""
    return f"{step.status}{code}, wall time {wall}"


# --- HTML ---------------------------------------------------------------------------------------


def md_table_to_html(text: str, caption: str = "") -> str:
    """A markdown pipe table as printed by the tool (header, ``|---|`` line, rows) as HTML;
    ``**x**`` cells in bold."""
    rows = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("|")]

    def cells(line: str) -> list[str]:
        inner = line.strip()[1:]
        inner = inner[:-1] if inner.endswith("|") else inner
        return [c.strip() for c in inner.split("|")]

    def fmt(cell: str) -> str:
        esc = html.escape(cell)
        return re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", esc)

    out = ["<table>"]
    if caption:
        out.append(f'<caption class="quick">{html.escape(caption)}</caption>')
    body = rows
    if len(rows) >= 2 and set(rows[1].replace("|", "").replace(" ", "")) <= set("-:"):
        out.append("<thead><tr>" + "".join(f"<th>{fmt(c)}</th>" for c in cells(rows[0])) + "</tr></thead>")
        body = rows[2:]
    out.append("<tbody>")
    for r in body:
        out.append("<tr>" + "".join(f"<td>{fmt(c)}</td>" for c in cells(r)) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _png_data(folder: Path, rel: str) -> str | None:
    try:
        data = (folder / rel).read_bytes()
    except OSError:
        return None
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def render_html(rep: Report, folder: Path) -> str:
    e = html.escape
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{e(rep.title)}</title>",
        f"<style>{_STYLE}</style></head><body>",
        f"<h1>{e(rep.title)}</h1>",
        '<ul class="meta">' + "".join(f"<li>{e(ln)}</li>" for ln in _summary_lines(rep, md=False)) + "</ul>",
    ]
    out.append("<h2>Contents</h2><ol>")
    for sec in rep.sections:
        out.append(f'<li><a href="#{e(sec.key)}">{e(sec.title)}</a> ({e(sec.status)})</li>')
    out.append("</ol>")
    for sec in rep.sections:
        out.append(f'<section id="{e(sec.key)}">')
        out.append(f"<h2>{e(sec.title)}</h2>")
        if sec.quick:
            out.append(f'<p class="quick">{e(_quick_caption(sec))}</p>')
        if sec.about:
            out.append(f"<p>{e(sec.about)}</p>")
        out.append(
            '<ul class="meta">' + "".join(f"<li>{e(ln)}</li>" for ln in _section_meta(rep, sec)) + "</ul>"
        )
        for step in sec.steps:
            out.append(f'<pre class="command">$ {e(step.command)}</pre>')
            cls = "status-" + step.status.replace(" ", "-")
            out.append(f'<p class="meta"><span class="{cls}">{e(_step_line(step))}</span></p>')
            for block in step.blocks:
                out.append(_html_block(block, sec, folder))
            if step.files:
                out.append(
                    '<p class="meta">Files (beside this report): '
                    + ", ".join(f"<code>{e(f)}</code>" for f in step.files)
                    + "</p>"
                )
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _html_block(block: Block, sec: Section, folder: Path) -> str:
    e = html.escape
    if block.kind == "table":
        return md_table_to_html(block.content, _quick_caption(sec))
    if block.kind == "figure":
        data = _png_data(folder, block.content)
        alt = block.caption or Path(block.content).name
        if data is None:
            return f'<p class="status-failed">figure {e(block.content)} is missing</p>'
        quick = f' <span class="quick">{e(_quick_caption(sec))}</span>' if sec.quick else ""
        return f'<figure><img src="{data}" alt="{e(alt)}"><figcaption>{e(alt)}{quick}</figcaption></figure>'
    if block.kind == "markdown":
        return _markdown_html(block.content)
    return f"<pre>{e(block.content)}</pre>"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_report(rep: Report, folder: Path) -> tuple[Path, Path]:
    """Write ``folder/report.md`` and ``folder/report.html`` (and the manifest the report
    can be rendered again from); returns the two paths."""
    import json

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sources").mkdir(exist_ok=True)
    _write_atomic(folder / "sources" / "manifest.json", json.dumps(rep.to_json(), indent=1) + "\n")
    md, page = folder / "report.md", folder / "report.html"
    _write_atomic(md, render_markdown(rep))
    _write_atomic(page, render_html(rep, folder))
    return md, page
