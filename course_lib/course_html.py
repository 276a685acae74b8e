"""The executed course as HTML pages and an index, so a learner without Jupyter can read along.

``make course`` (``course_lib.run_course``) calls :func:`write_course_html` after the run: one page per
executed notebook in ``<output dir>/html/``, failed ones too (their traceback is on the page), and an
``index.html`` with each notebook's title, its time from the run and whether it ran cleanly.

The workshop room may be offline, so a page needs nothing but itself: images are embedded (the
executed copies already hold them as base64), the CSS is inlined, and the CDN scripts of nbconvert's
``lab`` template that the course does not need (MathJax, Mermaid, require.js without widgets) are left
out. A notebook with widget outputs (tqdm bars, ``outcome_widget``) keeps nbconvert's widget manager,
loaded from unpkg: online its widgets show their final state, offline they are blank.

Videos from ``mediapy.show_video`` (every video the notebooks show) are embedded as ``data:video/mp4``
already; a video that an output only points at (``<video src="workspace/...mp4">``, as
``IPython.display.Video(path)`` writes) is copied into ``html/media/`` and the page points there, so the
folder can be copied or zipped whole.
"""

from __future__ import annotations

import hashlib
import html
import re
import shutil
import sys
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from urllib.parse import quote, unquote, urlparse

import nbformat
from bs4 import BeautifulSoup
from jinja2 import DictLoader
from nbconvert import HTMLExporter

COURSE_TITLE = "so100-course"
HTML_FOLDER = "html"
MEDIA_FOLDER = "media"
HEADING = re.compile(r"^ {0,3}#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)

PAGE_TEMPLATE = """{%- extends 'index.html.j2' -%}
{#- require.js only serves the widget manager; MathJax and Mermaid come from a CDN and the course has neither -#}
{%- block html_head_js_requirejs -%}{%- if "widgets" in nb.metadata -%}{{ super() }}{%- endif -%}{%- endblock -%}
{%- block html_head_js_mathjax -%}{%- endblock -%}
{%- block html_head_js_mermaidjs -%}{%- endblock -%}
{%- block body_header -%}
{{ super() }}
<nav style="padding: 0.5em 1em; font-family: sans-serif"><a href="index.html">← course index</a></nav>
{%- if resources.course_failure %}
<p style="margin: 0 1em; padding: 0.5em 1em; background: #fdecea; border-left: 4px solid #c62828;
font-family: sans-serif">This notebook
<a href="{{ resources.course_failure_anchor or '#' }}">{{ resources.course_failure | escape_html }}</a>;
that cell's output below shows why.</p>
{%- endif %}
{%- endblock body_header -%}
"""

INDEX_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 60em; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; width: 100%; }
th, td { text-align: left; padding: 0.4em 0.8em; border-bottom: 1px solid #ddd; vertical-align: top; }
td.time, th.time { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tr.failed td { background: #fdecea; }
tr.total td { font-weight: bold; border-bottom: none; }
.ok { color: #2e7d32; } .failed-text { color: #c62828; }
code { font-size: 0.9em; }
"""


@dataclass(frozen=True)
class NotebookSummary:
    """What the index says about one notebook, as the runner measured it (its time is already the
    text of the runner's time table, so the index and the table cannot disagree)."""

    name: str
    """File name of the executed copy in the output folder, e.g. ``03_inspect.ipynb``."""
    source: Path
    """The committed notebook: relative video and image paths in it are relative to its folder (the kernel's)."""
    time: str
    failed_cell: int | None = None
    error: str | None = None


def notebook_title(notebook: nbformat.NotebookNode, fallback: str) -> str:
    """The first markdown heading: how the course names a notebook to a reader, rather than its file name."""
    for cell in notebook.cells:
        if cell.cell_type == "markdown" and (match := HEADING.search(cell.source)):
            return match.group(1)
    return fallback


def page_exporter() -> HTMLExporter:
    """nbconvert's ``lab`` look, without the CDN scripts an offline room cannot load (see ``PAGE_TEMPLATE``)."""
    return HTMLExporter(template_name="lab", template_file="course_page.html.j2", embed_images=True,
                        extra_loaders=[DictLoader({"course_page.html.j2": PAGE_TEMPLATE})])


def _local_file(src: str, source_folder: Path) -> Path | None:
    """The file a ``src`` points at, or None for what the browser fetches itself (data:, http:, ...)."""
    parsed = urlparse(src)
    if parsed.scheme == "file":
        return Path(unquote(parsed.path))
    if parsed.scheme or parsed.netloc or not parsed.path:
        return None
    path = Path(unquote(parsed.path))
    return path if path.is_absolute() else source_folder / path


def _copy_media(path: Path, html_dir: Path) -> str:
    """Copy a video into ``media/``, named by a hash of where it came from (two notebooks' ``episode_0.mp4``
    stay apart); returns the page-relative ``src``."""
    digest = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]
    name = f"{digest}-{path.name}"
    (html_dir / MEDIA_FOLDER).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, html_dir / MEDIA_FOLDER / name)
    return f"{MEDIA_FOLDER}/{quote(name)}"


def copy_videos(page: str, source_folder: Path, html_dir: Path) -> tuple[str, list[str]]:
    """Point the page's videos that reference a local file at a copy in ``media/``: a path under
    ``workspace/`` means nothing to a browser opening the page elsewhere. Embedded (``data:``) and web
    videos are left alone. Returns the page and the ``src`` of each video whose file is missing."""
    if "<video" not in page:
        return page, []
    soup = BeautifulSoup(page, features="html.parser")
    missing, copied = [], False
    for tag in soup.select("video[src], video source[src]"):
        path = _local_file(str(tag["src"]), source_folder)
        if path is None:
            continue
        if not path.is_file():
            missing.append(str(tag["src"]))
            continue
        tag["src"], copied = _copy_media(path, html_dir), True
    return (str(soup) if copied else page), missing


def failure_text(summary: NotebookSummary) -> str:
    """``failed in cell 3 (ValueError: boom)``: the runner's own words for a failure."""
    where = f" in cell {summary.failed_cell}" if summary.failed_cell else ""
    return f"failed{where} ({summary.error})"


def failed_cell_anchor(notebook: nbformat.NotebookNode, cell_number: int | None) -> str:
    """``#cell-id=…`` of the failed cell, so a link lands on its traceback ('' when it has no id)."""
    cells = notebook.cells
    if cell_number is None or not 0 < cell_number <= len(cells) or not cells[cell_number - 1].get("id"):
        return ""
    return f"#cell-id={quote(cells[cell_number - 1].id)}"


def write_page(exporter: HTMLExporter, executed: Path, summary: NotebookSummary, html_dir: Path) -> tuple[str, str]:
    """Write ``<notebook>.html`` from the executed copy; returns the notebook's title and the failed cell's
    anchor, for the index (reading a notebook of embedded videos once is enough)."""
    notebook = nbformat.read(executed, as_version=4)
    title = notebook_title(notebook, executed.stem)
    anchor = failed_cell_anchor(notebook, summary.failed_cell) if summary.error else ""
    resources = {"metadata": {"name": title, "path": str(summary.source.parent)},
                 "course_failure": failure_text(summary) if summary.error else "", "course_failure_anchor": anchor}
    page, _ = exporter.from_notebook_node(notebook, resources=resources)
    page, missing = copy_videos(page, summary.source.parent, html_dir)
    for src in missing:
        print(f"  {summary.name}: no video file at {src}; its page links to it as it is", file=sys.stderr)
    (html_dir / f"{executed.stem}.html").write_text(page, encoding="utf-8")
    return title, anchor


def index_row(number: int, summary: NotebookSummary, title: str, anchor: str) -> str:
    """One table row: a learner sees what the notebook is, how long it took and whether it worked."""
    page = quote(f"{Path(summary.name).stem}.html")
    outcome = (f'<a class="failed-text" href="{page}{anchor}">{html.escape(failure_text(summary))}</a>'
               if summary.error else '<span class="ok">ok</span>')
    return (f'<tr class="{"failed" if summary.error else "ok"}"><td>{number}</td>'
            f'<td><a href="{page}">{html.escape(title)}</a><br><code>{html.escape(summary.name)}</code></td>'
            f'<td class="time">{html.escape(summary.time)}</td><td>{outcome}</td></tr>')


def index_page(title: str, rows: list[str], total_time: str, failures: int) -> str:
    """The whole index, CSS inlined and no script: it has to open from a USB stick in an offline room."""
    verdict = (f'<span class="failed-text">{failures} failed</span>' if failures
               else '<span class="ok">every notebook ran cleanly</span>')
    return f"""<!DOCTYPE html>
<html lang="en">
<head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><style>{INDEX_STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p>The course's notebooks as executed on {datetime.now():%Y-%m-%d %H:%M}, outputs included: {verdict}.
Each page reads without Jupyter; to run a notebook yourself, open it in <code>notebooks/</code>.</p>
<table>
<thead><tr><th>#</th><th>notebook</th><th class="time">time</th><th>result</th></tr></thead>
<tbody>
{chr(10).join(rows)}
<tr class="total"><td></td><td>total</td><td class="time">{html.escape(total_time)}</td><td></td></tr>
</tbody>
</table>
</body>
</html>
"""


def write_course_html(output_dir: Path, summaries: list[NotebookSummary], total_time: str,
                      title: str = COURSE_TITLE) -> Path:
    """Write a page per executed notebook in ``output_dir`` and the index, in course order; returns the index."""
    html_dir = output_dir / HTML_FOLDER
    html_dir.mkdir(parents=True, exist_ok=True)
    exporter = page_exporter()
    rows = []
    for number, summary in enumerate(summaries, start=1):
        page_title, anchor = write_page(exporter, output_dir / summary.name, summary, html_dir)
        rows.append(index_row(number, summary, page_title, anchor))
    failures = sum(bool(summary.error) for summary in summaries)
    index = html_dir / "index.html"
    index.write_text(index_page(title, rows, total_time, failures), encoding="utf-8")
    return index
