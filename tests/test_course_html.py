"""The executed course as HTML: a page per notebook (failed ones too), images and videos that travel with
the pages, and an index with the run's titles, times and failures."""

import contextlib
import io
import json
import re
from pathlib import Path

import nbformat
import pytest
from bs4 import BeautifulSoup
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

from course_lib import course_html, run_course

PNG_CELL = """import io
from IPython.display import Image, display
from PIL import Image as PILImage
buffer = io.BytesIO()
PILImage.new("RGB", (4, 4), "red").save(buffer, format="PNG")
display(Image(buffer.getvalue()))"""
REFERENCED_VIDEO_CELL = """from pathlib import Path
from IPython.display import Video
Path("workspace/videos").mkdir(parents=True, exist_ok=True)
Path("workspace/videos/clip.mp4").write_bytes(b"not really an mp4")
Video("workspace/videos/clip.mp4")"""
EMBEDDED_VIDEO_CELL = """from IPython.display import HTML
HTML('<video controls><source src="data:video/mp4;base64,AAAA" type="video/mp4"/></video>')"""


def write_notebook(path: Path, title: str, *sources: str) -> Path:
    notebook = new_notebook(cells=[new_markdown_cell(f"Intro text.\n\n# {title}\n\nMore text."),
                                   *map(new_code_cell, sources)])
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(notebook, path)
    return path


@pytest.fixture(scope="module")
def course(tmp_path_factory: pytest.TempPathFactory):
    """One run of the runner (HTML on by default) over a notebook with text, an image and two videos,
    then one that fails; kernels cost seconds, so only this one run."""
    folder = tmp_path_factory.mktemp("course")
    first = write_notebook(folder / "10_first.ipynb", "10 · First steps", "print('hello course')", PNG_CELL,
                           REFERENCED_VIDEO_CELL, EMBEDDED_VIDEO_CELL)
    broken = write_notebook(folder / "20_broken.ipynb", "20 · Broken <on purpose>", "raise ValueError('boom')")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = run_course.main([str(first), str(broken), "--output-dir", str(folder / "build")])
    return folder, status, out.getvalue(), err.getvalue()


def page(course, name: str) -> BeautifulSoup:
    return BeautifulSoup((course[0] / "build" / "html" / name).read_text(encoding="utf-8"), "html.parser")


def test_every_executed_notebook_gets_a_page_and_the_run_still_fails_on_the_bad_one(course) -> None:
    folder, status, out, _ = course
    assert status == 1
    assert sorted(path.name for path in (folder / "build" / "html").glob("*.html")) == [
        "10_first.html", "20_broken.html", "index.html"]
    assert f"HTML pages (readable without Jupyter): {folder / 'build' / 'html' / 'index.html'}" in out


def test_page_shows_text_and_embeds_the_image(course) -> None:
    first = page(course, "10_first.html")
    assert "hello course" in first.get_text()
    assert first.title.string == "10 · First steps"
    sources = [img["src"] for img in first.find_all("img")]
    assert len(sources) == 1 and sources[0].startswith("data:image/png;base64,")


def test_referenced_video_is_copied_next_to_the_pages_and_embedded_ones_stay(course) -> None:
    folder = course[0]
    videos = page(course, "10_first.html").find_all("video")
    local = [video["src"] for video in videos if video.has_attr("src")]
    assert len(local) == 1 and re.fullmatch(r"media/[0-9a-f]{8}-clip\.mp4", local[0])
    assert (folder / "build" / "html" / local[0]).read_bytes() == b"not really an mp4"
    embedded = [source["src"] for video in videos for source in video.find_all("source")]
    assert embedded == ["data:video/mp4;base64,AAAA"]


def test_failed_notebook_page_shows_the_error_and_links_to_the_cell(course) -> None:
    broken = page(course, "20_broken.html")
    banner = broken.find("a", string=re.compile("failed in cell"))
    assert banner.get_text() == "failed in cell 2 (ValueError: boom)"
    assert broken.find(id=banner["href"][1:]) is not None  # the anchor is the failing cell
    assert "ValueError" in broken.get_text() and "boom" in broken.get_text()


def test_index_lists_notebooks_in_order_with_titles_run_times_and_results(course) -> None:
    folder, _, out, _ = course
    table_times = {line.split()[0]: line.split()[1] for line in out.splitlines()
                   if line.startswith(("10_first.ipynb", "20_broken.ipynb", "total "))}
    index = page(course, "index.html")
    assert index.h1.get_text() == course_html.COURSE_TITLE
    rows = [[cell.get_text(" ", strip=True) for cell in row.find_all("td")] for row in index.tbody.find_all("tr")]
    assert rows == [
        ["1", "10 · First steps 10_first.ipynb", table_times["10_first.ipynb"], "ok"],
        ["2", "20 · Broken <on purpose> 20_broken.ipynb", table_times["20_broken.ipynb"],
         "failed in cell 2 (ValueError: boom)"],
        ["", "total", table_times["total"], ""]]
    links = [a["href"] for a in index.find_all("a")]
    assert links[:2] == ["10_first.html", "20_broken.html"] and links[2].startswith("20_broken.html#cell-id=")
    timings = json.loads((folder / "build" / "timings.json").read_text())
    assert [run_course.clock(run["seconds"]) for run in timings] == [rows[0][2], rows[1][2]]


def test_pages_load_nothing_from_the_internet(course) -> None:
    for name in ("index.html", "10_first.html", "20_broken.html"):
        soup = page(course, name)
        assert soup.find_all("script", src=True) == [], name
        assert soup.find_all("link", rel="stylesheet") == [], name


def test_no_html_flag_writes_only_the_executed_copies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    notebook = write_notebook(tmp_path / "a.ipynb", "A")

    def fake_run(path: Path, output_dir: Path, *_) -> run_course.NotebookRun:
        output_dir.mkdir(parents=True, exist_ok=True)
        nbformat.write(nbformat.read(path, as_version=4), output_dir / path.name)
        return run_course.NotebookRun(path.name, 1.0)

    monkeypatch.setattr(run_course, "run_notebook", fake_run)
    with contextlib.redirect_stdout(io.StringIO()):
        assert run_course.main([str(notebook), "--output-dir", str(tmp_path / "off"), "--no-html"]) == 0
        assert run_course.main([str(notebook), "--output-dir", str(tmp_path / "on")]) == 0
    assert sorted(path.name for path in (tmp_path / "off").iterdir()) == ["a.ipynb", "timings.json"]
    assert (tmp_path / "on" / "html" / "index.html").is_file()


def test_title_is_the_first_markdown_heading_or_the_file_name() -> None:
    notebook = new_notebook(cells=[new_code_cell("# a comment, not a heading"), new_markdown_cell("no heading"),
                                   new_markdown_cell("text\n## 03 · Inspect ##\n# later")])
    assert course_html.notebook_title(notebook, "03_inspect") == "03 · Inspect"
    assert course_html.notebook_title(new_notebook(), "03_inspect") == "03_inspect"


def test_video_sources_off_disk_or_on_the_web_are_left_as_they_are(tmp_path: Path) -> None:
    page_in = ('<video src="https://example.org/a.mp4"></video><video src="gone/b.mp4"></video>'
               '<video><source src="data:video/mp4;base64,AAAA"></video>')
    page_out, missing = course_html.copy_videos(page_in, tmp_path, tmp_path / "html")
    assert page_out == page_in and missing == ["gone/b.mp4"]
    assert not (tmp_path / "html").exists()
