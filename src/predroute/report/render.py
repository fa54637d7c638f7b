"""Render collected results as one Markdown report and one self-contained HTML report."""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

from predroute.report.collect import RunResult, flatten


def _fmt(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:.4g}"


def summary_table(runs: list[RunResult]) -> list[str]:
    """Markdown table of flat numeric leaves: one row per key, one column per run."""
    flat = [flatten(r.results) for r in runs]
    keys = list(dict.fromkeys(k for f in flat for k in f))
    if not keys:
        return ["(no numeric values in results.json)"]
    lines = ["| key | " + " | ".join(r.name.replace("|", "/") for r in runs) + " |", "|---|" + "---|" * len(runs)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(_fmt(f[k]) if k in f else "" for f in flat) + " |")
    return lines


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(path.resolve(), base.resolve())).as_posix()


def render_markdown(runs: list[RunResult], out: Path, title: str) -> str:
    """The report: a summary table over runs, then per run its Markdown tables (verbatim) and figures."""
    lines = [f"# {title}", "", f"{len(runs)} result file(s):", ""]
    lines += [f"- `{r.name}`: `{_rel(r.folder / 'results.json', out.parent)}`" for r in runs]
    lines += ["", "## Summary (numeric values of results.json)", "", *summary_table(runs)]
    for r in runs:
        lines += ["", f"## {r.name}", ""]
        for t in r.tables:
            lines += [f"### {_rel(t, r.folder)}", "", t.read_text(encoding="utf-8").rstrip(), ""]
        for fig in r.figures:
            lines += [f"![{_rel(fig, r.folder)}]({_rel(fig, out.parent)})", ""]
    return "\n".join(lines).rstrip() + "\n"


def _table_html(rows: list[str]) -> str:
    cells = [[html.escape(c.strip()) for c in row.strip().strip("|").split("|")] for row in rows]
    body = [c for c in cells[1:] if not all(set(x) <= set("-: ") for x in c)]  # drop the |---| rule
    out = ["<table>", "<tr>" + "".join(f"<th>{c}</th>" for c in cells[0]) + "</tr>"]
    out += ["<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in body]
    return "\n".join(out + ["</table>"])


def markdown_to_html(text: str, figures: dict[str, Path]) -> str:
    """A small converter for what the report writes: headings, pipe tables, list items, images
    (embedded as base64 so the HTML file stands alone) and paragraphs."""
    out, table = [], []
    for line in text.splitlines() + [""]:
        if line.lstrip().startswith("|"):
            table.append(line)
            continue
        if table:
            out.append(_table_html(table))
            table = []
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            level = min(len(s) - len(s.lstrip("#")), 6)
            out.append(f"<h{level}>{html.escape(s[level:].strip())}</h{level}>")
        elif s.startswith("![") and s.endswith(")") and s[s.index("](") + 2:-1] in figures:
            fig = figures[s[s.index("](") + 2:-1]]
            data = base64.b64encode(fig.read_bytes()).decode()
            alt = html.escape(s[2:s.index("](")])
            out.append(f'<figure><img alt="{alt}" src="data:image/png;base64,{data}"><figcaption>{alt}</figcaption></figure>')
        elif s.startswith("- "):
            out.append(f"<ul><li>{html.escape(s[2:])}</li></ul>")
        else:
            out.append(f"<p>{html.escape(s)}</p>")
    style = "body{font-family:sans-serif;max-width:70em;margin:auto}table{border-collapse:collapse}" \
            "td,th{border:1px solid #bbb;padding:2px 6px}img{max-width:100%}"
    return f"<!doctype html>\n<html><head><meta charset='utf-8'><style>{style}</style></head><body>\n" + \
        "\n".join(out) + "\n</body></html>\n"


def figure_links(runs: list[RunResult], out: Path) -> dict[str, Path]:
    """Markdown image target -> file, for embedding in HTML."""
    return {_rel(f, out.parent): f for r in runs for f in r.figures}
