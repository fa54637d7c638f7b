"""`predroute report`: gather results.json files from run and study folders into one report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from predroute.io import atomic_text
from predroute.report.collect import collect
from predroute.report.render import figure_links, markdown_to_html, render_markdown


def report(
    paths: Annotated[list[Path], tyro.conf.Positional],
    out: Path = Path("report.md"),
    title: str = "predroute report",
) -> int:
    """Gather results.json files (searched recursively) into one Markdown and one HTML report.

    Args:
        paths: Run or study folders (searched recursively) or results.json files.
        out: Markdown report to write; the HTML report goes beside it with the suffix .html.
        title: Report title.
    """
    out = Path(out)
    html_out = out.with_suffix(".html")
    runs = collect(paths, exclude=[out, html_out])
    text = render_markdown(runs, out, title)
    atomic_text(out, text)
    atomic_text(html_out, markdown_to_html(text, figure_links(runs, out)))
    n_tab = sum(len(r.tables) for r in runs)
    n_fig = sum(len(r.figures) for r in runs)
    print(f"wrote {out} and {html_out}: {len(runs)} result file(s), {n_tab} table(s), {n_fig} figure(s)")
    return 0
