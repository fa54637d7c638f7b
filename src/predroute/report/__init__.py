"""Reports: gather results.json files from run and study folders into one Markdown and HTML report
(DESIGN.md, "evaluation": statistics, reports and figures)."""

from predroute.report.collect import RunResult, collect, flatten
from predroute.report.render import markdown_to_html, render_markdown, summary_table

__all__ = ["RunResult", "collect", "flatten", "markdown_to_html", "render_markdown", "summary_table"]
