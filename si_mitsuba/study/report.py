"""The main job's report: one offline HTML page with every figure and table.

A study contributes :class:`Section` objects; :func:`write_report` lays them
out. Figures are PNG files referenced relative to the report, so the folder
``out/`` can be copied and opened anywhere without a network.
"""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence


@dataclass
class Figure:
    path: Path          # PNG file, inside the report's folder
    caption: str        # one sentence: what the figure shows


@dataclass
class Table:
    caption: str
    header: Sequence[str]
    rows: Sequence[Sequence[object]]


@dataclass
class Section:
    title: str
    text: str = ""                                  # paragraph(s) of plain text
    figures: list[Figure] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)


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
p.meta { color: #666; font-size: 0.85em; }
"""


def render_html(title: str, sections: Sequence[Section], meta: str, root: Path) -> str:
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1><p class='meta'>{html.escape(meta)}</p>",
        "<ul>" + "".join(f"<li><a href='#s{i}'>{html.escape(s.title)}</a></li>"
                         for i, s in enumerate(sections)) + "</ul>",
    ]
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
            parts.append(f"<figure><a href='{rel.as_posix()}'><img src='{rel.as_posix()}'></a>"
                         f"<figcaption>{html.escape(f.caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(path: Path, title: str, sections: Sequence[Section], meta: str = "") -> Path:
    from .output import atomic_write

    text = render_html(title, sections, meta, path.parent)
    return atomic_write(path, lambda tmp: tmp.write_text(text))
