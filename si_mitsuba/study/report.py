"""The main job's report: one offline HTML page with every figure and table.

A study contributes :class:`Section` objects; :func:`write_report` lays them
out. Figures are PNG files referenced relative to the report, so the folder
``out/`` can be copied and opened anywhere without a network.

The page opens with the findings: each :class:`Finding` a section carries
(a claim of the paper, what this run measured, the verdict), gathered into
one table before the sections that show how. The studies fill them from
their own results, so the table says what this run found.

A run in which a study failed does not replace the last good report:
:func:`write_report` with ``failed`` set writes :data:`FAILED_NAME` beside
it instead, and that page names the good one (:func:`report_paths`).
"""

from __future__ import annotations

import html
import time
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

FAILED_NAME = "report.failed.html"
"""The report of a run in which a study failed, beside the good ``report.html``."""


@dataclass
class Figure:
    path: Path  # PNG file, inside the report's folder
    caption: str  # one sentence: what the figure shows


@dataclass
class Table:
    caption: str
    header: Sequence[str]
    rows: Sequence[Sequence[object]]


@dataclass
class Finding:
    """One line of the report's opening table: a claim (of the paper, or a
    question the study answers), what this run measured, and the verdict
    (``confirmed``, ``not confirmed``, ``partly``, or the answer)."""

    claim: str
    measured: str
    verdict: str


@dataclass
class Section:
    title: str
    text: str = ""  # paragraph(s) of plain text
    figures: list[Figure] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    findings: list[Finding] = field(default_factory=list)


def _cell(x: object) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    return html.escape(str(x))


_CSS = """
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
h1 { border-bottom: 2px solid #444; } h2 { margin-top: 2em; border-bottom: 1px solid #aaa; }
figure { display: inline-block; margin: 1em 1em 1em 0; vertical-align: top; max-width: 100%; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; max-width: 640px; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
td, th { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th { background: #eee; } caption { text-align: left; font-weight: bold; padding: 4px 0; }
table.findings td { text-align: left; vertical-align: top; }
p.meta { color: #666; font-size: 0.85em; }
p.failed { background: #fdd; border: 1px solid #c66; padding: 0.5em; }
"""


def _findings_table(sections: Sequence[Section]) -> str:
    rows = [(i, f) for i, s in enumerate(sections) for f in s.findings]
    if not rows:
        return ""
    body = "".join(
        f"<tr><td>{html.escape(f.claim)}</td><td>{html.escape(f.measured)}</td>"
        f"<td><b>{html.escape(f.verdict)}</b></td><td><a href='#s{i}'>how</a></td></tr>"
        for i, f in rows
    )
    return (
        "<h2 id='findings'>Findings</h2><table class='findings'><caption>Each claim, what this run measured, "
        "and the verdict (the sections below show how)</caption><tr><th>claim</th><th>measured</th>"
        f"<th>verdict</th><th>section</th></tr>{body}</table>"
    )


def render_html(title: str, sections: Sequence[Section], meta: str, root: Path, notice: str = "") -> str:
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1><p class='meta'>{html.escape(meta)}</p>",
    ]
    if notice:
        parts.append(f"<p class='failed'>{html.escape(notice)}</p>")
    parts.append(_findings_table(sections))
    parts.append(
        "<ul>"
        + "".join(f"<li><a href='#s{i}'>{html.escape(s.title)}</a></li>" for i, s in enumerate(sections))
        + "</ul>"
    )
    for i, s in enumerate(sections):
        parts.append(f"<h2 id='s{i}'>{html.escape(s.title)}</h2>")
        for para in filter(None, (p.strip() for p in s.text.split("\n\n"))):
            parts.append(f"<p>{html.escape(para)}</p>")
        for t in s.tables:
            head = "".join(f"<th>{html.escape(str(h))}</th>" for h in t.header)
            body = "".join("<tr>" + "".join(f"<td>{_cell(c)}</td>" for c in r) + "</tr>" for r in t.rows)
            parts.append(f"<table><caption>{html.escape(t.caption)}</caption><tr>{head}</tr>{body}</table>")
        for f in s.figures:
            rel = Path(f.path).resolve().relative_to(root.resolve())
            url = html.escape(urllib.parse.quote(rel.as_posix()), quote=True)  # a file name is not markup
            parts.append(
                f"<figure><a href='{url}'><img src='{url}'></a>"
                f"<figcaption>{html.escape(f.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


def report_paths(path: Path) -> tuple[Path, Path]:
    """``(good, failed)``: the report ``path`` and the failed run's page beside it."""
    path = Path(path)
    return path, path.with_name(FAILED_NAME)


def write_report(
    path: Path, title: str, sections: Sequence[Section], meta: str = "", failed: Sequence[str] = ()
) -> Path:
    """Write the report and return where it went. Without ``failed`` (the
    names of the studies that raised) it is ``path``, and a failed page
    left by an earlier run is removed. With ``failed`` it is the failed page
    beside ``path`` (:data:`FAILED_NAME`), which says where the last good
    report is; ``path`` itself is left as it was."""
    from ..files import atomic_write

    path = Path(path)
    good, bad = report_paths(path)
    notice = ""
    if failed:
        if good.is_file():
            when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(good.stat().st_mtime))
            where = f"The last good report is kept: {good.name} beside this page (written {when})."
        else:
            where = f"There is no good report yet ({good.name} is written by a run in which every study succeeds)."
        notice = f"FAILED: {', '.join(failed)} raised an error in this run, so this report is incomplete. {where}"
    target = bad if failed else good
    text = render_html(title, sections, meta, path.parent, notice)
    atomic_write(target, lambda tmp: tmp.write_text(text))
    if not failed and bad.is_file():
        bad.unlink()
    return target
