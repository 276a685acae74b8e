"""The course runner: progress per cell, executed copies elsewhere, the failing notebook and cell named."""

import contextlib
import io
import json
from pathlib import Path

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

from course_lib import run_course


def write_notebook(path: Path, *sources: str) -> Path:
    notebook = new_notebook(cells=[new_markdown_cell("# a notebook"), *map(new_code_cell, sources)])
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(notebook, path)
    return path


@pytest.fixture(scope="module")
def course(tmp_path_factory: pytest.TempPathFactory):
    """One run over a passing and a failing notebook (a kernel start costs seconds, so only one)."""
    folder = tmp_path_factory.mktemp("course")
    good = write_notebook(folder / "good.ipynb", "import time\ntime.sleep(0.3)", "print('hello')")
    bad = write_notebook(folder / "bad.ipynb", "x = 1", "raise ValueError('boom')", "print('never runs')")
    sources = {path: path.read_text() for path in (good, bad)}
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = run_course.main([str(good), str(bad), "--output-dir", str(folder / "build"), "--heartbeat", "0.1"])
    return folder, sources, status, out.getvalue(), err.getvalue()


def test_exit_status_and_message_name_the_failing_notebook_and_cell(course) -> None:
    _, _, status, _, err = course
    assert status == 1
    assert "bad.ipynb cell 3 (ValueError: boom)" in err and "good.ipynb" not in err


def test_progress_shows_each_cell_starting_and_ending_with_times(course) -> None:
    out = course[3]
    assert "[good.ipynb cell 2/3] ▶ time.sleep(0.3)" in out
    assert "[good.ipynb cell 2/3] … still running" in out
    assert "[good.ipynb cell 3/3] ✓ 0:00  (notebook" in out and ", total " in out
    assert "[bad.ipynb cell 3/4] ✗" in out and "never runs" not in out
    assert "✗ bad.ipynb failed in cell 3 (ValueError: boom)" in out


def test_executed_copies_hold_outputs_and_the_sources_stay_clean(course) -> None:
    folder, sources = course[:2]
    for path, text in sources.items():
        assert path.read_text() == text
    executed = nbformat.read(folder / "build" / "good.ipynb", as_version=4)
    assert executed.cells[2].outputs[0]["text"] == "hello\n"
    failed = nbformat.read(folder / "build" / "bad.ipynb", as_version=4)
    assert failed.cells[2].outputs[0]["ename"] == "ValueError"


def test_timings_record_every_executed_cell(course) -> None:
    folder = course[0]
    runs = {run["name"]: run for run in json.loads((folder / "build" / "timings.json").read_text())}
    assert [cell["number"] for cell in runs["good.ipynb"]["cells"]] == [2, 3]
    assert runs["good.ipynb"]["cells"][0]["seconds"] >= 0.3
    assert runs["bad.ipynb"]["failed_cell"] == 3 and runs["bad.ipynb"]["error"] == "ValueError: boom"


def test_time_table_has_a_row_per_notebook_and_a_total() -> None:
    runs = [run_course.NotebookRun("a.ipynb", 65, [run_course.CellTime(2, "train(run)", 60)]),
            run_course.NotebookRun("b.ipynb", 3605, failed_cell=4, error="ValueError: boom")]
    table = run_course.time_table(runs).splitlines()
    assert table[1].split()[:2] == ["a.ipynb", "1:05"] and "cell 2 (1:00): train(run)" in table[1]
    assert "failed in cell 4" in table[2] and "1:00:05" in table[2]
    assert table[3].split() == ["total", "1:01:10"]


def test_cell_description_skips_imports_and_comments() -> None:
    assert run_course.describe_cell("from x import y\n# why\n\nresult = train(run)\nprint(result)") == "result = train(run)"
