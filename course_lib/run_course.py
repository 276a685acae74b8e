"""Run the course's notebooks top to bottom and say what is happening: ``make course`` calls this.

``jupyter nbconvert --execute`` is silent until a notebook ends, and at workshop scale the course
takes more than an hour, so a learner cannot tell a long training cell from a hang. This runner
prints each code cell as it starts and ends, with its time and the running total, a line every few
minutes while a long cell runs, and at the end a table of the time per notebook (the numbers the
README and each notebook's **Time** line are filled in from).

The committed notebooks are only read; executed copies (outputs included, errors too) go to the
output folder. The exit status is 1 when a cell fails, and the failing notebook and cell are named.
The executed copies are also written as HTML pages with an index (``<output dir>/html/index.html``,
see ``course_lib.course_html``) for a learner without Jupyter; ``--no-html`` skips them.

    python -m course_lib.run_course notebooks/*.ipynb                 # what make course runs
    python -m course_lib.run_course notebooks/03_inspect.ipynb --output-dir build/notebooks
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError
from traitlets.config import Config

from course_lib import course_html

HEARTBEAT_S = 300.0
SHOWN_SOURCE_CHARACTERS = 70


def clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour): easy to read and to add up."""
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def describe_cell(source: str) -> str:
    """The line that says what a cell does: its first line that is not an import, a comment or blank."""
    lines = [line.strip() for line in source.splitlines()]
    telling = [line for line in lines if line and not line.startswith(("import ", "from ", "#"))]
    line = (telling or lines or [""])[0]
    return line if len(line) <= SHOWN_SOURCE_CHARACTERS else line[: SHOWN_SOURCE_CHARACTERS - 1] + "…"


@dataclass
class CellTime:
    number: int
    """Position in the notebook counting every cell, 1 for the first (what a reader scrolling sees)."""
    description: str
    seconds: float


@dataclass
class NotebookRun:
    """How one notebook went: the time of each code cell, and the cell that failed, if one did."""

    name: str
    seconds: float = 0.0
    cells: list[CellTime] = field(default_factory=list)
    failed_cell: int | None = None
    error: str | None = None


class Progress:
    """nbclient's cell hooks, printing one line when a code cell starts and one when it ends."""

    def __init__(self, run: NotebookRun, total_cells: int, course_start: float, heartbeat_s: float):
        self.run = run
        self.total_cells = total_cells
        self.course_start = course_start
        self.notebook_start = time.perf_counter()
        self.heartbeat_s = heartbeat_s
        self.cell_start = 0.0
        self.running: threading.Event | None = None

    def _prefix(self, cell_index: int) -> str:
        return f"  [{self.run.name} cell {cell_index + 1}/{self.total_cells}]"

    def started(self, cell, cell_index: int, **_) -> None:
        if cell.cell_type != "code" or not cell.source.strip():
            return
        self.cell_start = time.perf_counter()
        self.run.failed_cell = cell_index + 1  # until it finishes
        print(f"{self._prefix(cell_index)} ▶ {describe_cell(cell.source)}", flush=True)
        self.running = threading.Event()
        threading.Thread(target=self._heartbeat, args=(cell_index, self.running), daemon=True).start()

    def executed(self, cell, cell_index: int, execute_reply: dict | None = None, **_) -> None:
        """Called after every code cell, failed ones too (nbclient raises their error afterwards)."""
        self.running.set()
        seconds = time.perf_counter() - self.cell_start
        self.run.cells.append(CellTime(cell_index + 1, describe_cell(cell.source), seconds))
        failed = bool(execute_reply) and execute_reply["content"]["status"] == "error"
        if not failed:
            self.run.failed_cell = None
        print(f"{self._prefix(cell_index)} {'✗' if failed else '✓'} {clock(seconds)}  (notebook "
              f"{clock(time.perf_counter() - self.notebook_start)}, total {clock(time.perf_counter() - self.course_start)})",
              flush=True)

    def _heartbeat(self, cell_index: int, done: threading.Event) -> None:
        while not done.wait(self.heartbeat_s):
            print(f"{self._prefix(cell_index)} … still running ({clock(time.perf_counter() - self.cell_start)})",
                  flush=True)

    def stop(self) -> None:
        if self.running:
            self.running.set()


def _error_summary(error: Exception) -> str:
    """One line: the exception name and the first line of its message (the executed copy has the rest)."""
    name, message = ((error.ename, error.evalue) if isinstance(error, CellExecutionError)
                     else (type(error).__name__, str(error)))
    return f"{name}: {(message.strip().splitlines() or [''])[0]}"


def run_notebook(path: Path, output_dir: Path, course_start: float, timeout_s: int | None = None,
                 heartbeat_s: float = HEARTBEAT_S) -> NotebookRun:
    """Execute one notebook in a fresh kernel, its own folder as working directory; save the executed copy.

    The kernel talks over a local socket file (IPC) instead of TCP: nothing listens on a network
    port, and the kernel has no reason to print its "running over TCP without encryption" warning.
    """
    notebook = nbformat.read(path, as_version=4)
    run = NotebookRun(path.name)
    progress = Progress(run, len(notebook.cells), course_start, heartbeat_s)
    print(f"▶ {path} ({sum(c.cell_type == 'code' for c in notebook.cells)} code cells)", flush=True)
    with tempfile.TemporaryDirectory(prefix="course-kernel-") as sockets:
        local_sockets = Config()
        local_sockets.KernelManager.transport = "ipc"
        local_sockets.KernelManager.ip = str(Path(sockets) / "kernel")
        client = NotebookClient(notebook, config=local_sockets, timeout=timeout_s,
                                kernel_name=notebook.metadata.get("kernelspec", {}).get("name", "python3"),
                                resources={"metadata": {"path": str(path.parent)}},
                                on_cell_start=progress.started, on_cell_executed=progress.executed)
        try:
            client.execute()
        except (CellExecutionError, CellTimeoutError, DeadKernelError) as error:
            run.error = _error_summary(error)
        finally:
            progress.stop()
    run.seconds = time.perf_counter() - progress.notebook_start
    output_dir.mkdir(parents=True, exist_ok=True)
    nbformat.write(notebook, output_dir / path.name)
    outcome = f"failed in cell {run.failed_cell} ({run.error})" if run.error else "finished"
    print(f"{'✗' if run.error else '✓'} {path.name} {outcome} after {clock(run.seconds)}; executed copy: "
          f"{output_dir / path.name}", flush=True)
    return run


def time_table(runs: list[NotebookRun]) -> str:
    """Time per notebook, its slowest cell, and the total: what the README's time claims need."""
    rows = [("notebook", "time", "slowest cell", "status")]
    for run in runs:
        slowest = max(run.cells, key=lambda cell: cell.seconds, default=None)
        rows.append((run.name, clock(run.seconds),
                     f"cell {slowest.number} ({clock(slowest.seconds)}): {slowest.description}" if slowest else "",
                     f"failed in cell {run.failed_cell}" if run.error else "ok"))
    rows.append(("total", clock(sum(run.seconds for run in runs)), "", ""))
    widths = [max(len(row[column]) for row in rows) for column in range(3)]
    return "\n".join(f"{row[0]:<{widths[0]}}  {row[1]:>{widths[1]}}  {row[2]:<{widths[2]}}  {row[3]}".rstrip()
                     for row in rows)


def write_html(runs: list[NotebookRun], notebooks: list[Path], output_dir: Path) -> bool:
    """The HTML pages and their index, with the time table's numbers; False (and why, on stderr) if they
    could not be written: they come after a run of an hour whose executed copies and timings are saved
    already, so a broken page is reported, not raised over the time table."""
    summaries = [course_html.NotebookSummary(run.name, path, clock(run.seconds), run.failed_cell, run.error)
                 for run, path in zip(runs, notebooks)]
    try:
        index = course_html.write_course_html(output_dir, summaries, clock(sum(run.seconds for run in runs)))
    except Exception as error:  # any exporter failure: the run's results are kept either way
        print(f"\nCould not write the HTML pages: {type(error).__name__}: {error}", file=sys.stderr)
        return False
    print(f"\nHTML pages (readable without Jupyter): {index}", flush=True)
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Execute notebooks with per-cell progress and a time table.")
    parser.add_argument("notebooks", nargs="+", type=Path, help="notebooks to run, in this order")
    parser.add_argument("--output-dir", type=Path, default=Path("build/notebooks"),
                        help="where the executed copies and timings.json go (default: build/notebooks)")
    parser.add_argument("--timeout", type=int, help="seconds one cell may run (default: no limit)")
    parser.add_argument("--heartbeat", type=float, default=HEARTBEAT_S,
                        help=f"seconds between 'still running' lines of a long cell (default: {HEARTBEAT_S:g})")
    parser.add_argument("--no-html", dest="html", action="store_false",
                        help="skip the HTML pages and their index (default: write them to <output dir>/html)")
    args = parser.parse_args(argv)
    missing = [str(path) for path in args.notebooks if not path.is_file()]
    if missing:
        parser.error(f"no such notebook: {', '.join(missing)} (pass paths like notebooks/00_setup.ipynb)")
    start = time.perf_counter()
    runs = [run_notebook(path, args.output_dir, start, args.timeout, args.heartbeat) for path in args.notebooks]
    (args.output_dir / "timings.json").write_text(json.dumps([asdict(run) for run in runs], indent=1))
    print("\n" + time_table(runs), flush=True)
    html_written = write_html(runs, args.notebooks, args.output_dir) if args.html else True
    failed = [f"{run.name} cell {run.failed_cell} ({run.error})" for run in runs if run.error]
    if failed:
        print("\nFailed: " + "; ".join(failed) + f". The executed copies in {args.output_dir} show the tracebacks.",
              file=sys.stderr)
        return 1
    return 0 if html_written else 1


if __name__ == "__main__":
    raise SystemExit(main())
