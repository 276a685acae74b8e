"""Load a recorded dataset from local disk, and say what is wrong with one that does not load.

A recording that was killed or crashed leaves unfinished parquet files that LeRobot reports as a
deep stack trace; :func:`load_local_dataset` turns that into a :class:`DamagedDatasetError` that
names the damaged files and the way out (salvage, or record again). The feature names every other
module of :mod:`course_lib.datasets` reads are defined here too.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from datasets.exceptions import DatasetGenerationError
from lerobot.datasets import LeRobotDataset


STATE = "observation.state"
ACTION = "action"
CAMERA_PREFIX = "observation.images."
RECORD_AGAIN_HINT = (
    "Record it again with notebook 02 (or `lerobot-record`; `--resume=true` only appends to a dataset "
    "that was finalized)."
)


def salvage_hint(root: Path) -> str:
    """The way out of a dataset that a killed or crashed recording left behind.

    ``--resume=true`` cannot help there: resuming reads the same unfinished files and fails.
    """
    return (
        "A `lerobot-record` session that is killed or crashes leaves its files unfinished, and "
        "`--resume=true` cannot complete them. Run `python -m course_lib.salvage "
        f"{root}` to keep every episode that reached disk (the original folder is kept aside), "
        "or record it again with notebook 02 (or `lerobot-record`)."
    )


def _missing_parts(root: Path) -> list[str]:
    """The files a finalized v3 dataset always has and that are absent under ``root``."""
    required = ["meta/info.json", "meta/tasks.parquet", "meta/episodes", "data"]
    return [part for part in required if not (root / part).exists()]


class DamagedDatasetError(ValueError):
    """A parquet file of a dataset cannot be read; the message names each file and the fix."""


def parquet_problem(path: Path, read_all: bool = False) -> str | None:
    """Why pyarrow cannot read ``path``, or None when it can.

    Reading only the footer is enough for the usual damage (a truncated, zero-filled or never
    finished file all lose their footer) and costs milliseconds; ``read_all`` also decodes every
    page, for damage inside a file whose footer survived.
    """
    try:
        pq.read_table(path) if read_all else pq.read_metadata(path)
    except (pa.ArrowException, OSError) as error:
        return str(error)
    return None


def damaged_parquet_files(root: Path, read_all: bool = False) -> dict[Path, str]:
    """Every parquet file under ``meta/`` and ``data/`` that cannot be read, with the reason."""
    files = sorted(Path(root, "meta").rglob("*.parquet")) + sorted(Path(root, "data").rglob("*.parquet"))
    return {path: problem for path in files if (problem := parquet_problem(path, read_all))}


def damaged_dataset_error(root: Path, damaged: dict[Path, str]) -> DamagedDatasetError:
    """An error naming each unreadable file (LeRobot's own names none, or only in a log line)."""
    listing = "; ".join(f"{path.relative_to(root)} ({problem})" for path, problem in damaged.items())
    return DamagedDatasetError(
        f"{root} has damaged parquet files: {listing}. Restore the folder from a copy if you have "
        f"one. Otherwise run `python -m course_lib.salvage {root}`: it keeps every episode that can "
        "still be read (the damaged folder is kept aside), and you re-record the episodes it reports "
        "lost."
    )


def load_local_dataset(root: Path, repo_id: str | None = None) -> LeRobotDataset:
    """Open a dataset from disk only, with an error that says what is wrong.

    ``LeRobotDataset`` falls back to the Hugging Face Hub when local files are missing, which
    offline turns a typo in a path into a confusing download error (and creates the empty folder);
    and a damaged parquet file surfaces as ``datasets``' "An error occurred while generating the
    dataset", naming the file at best in an earlier log line. We check the folder and the files
    first and name the missing or damaged piece instead.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"No dataset folder at {root}. {RECORD_AGAIN_HINT}")
    missing = _missing_parts(root)
    if missing:
        raise FileNotFoundError(
            f"{root} is not a finalized LeRobot v3 dataset: missing {', '.join(missing)}. "
            f"{salvage_hint(root)}"
        )
    version = json.loads((root / "meta/info.json").read_text()).get("codebase_version", "?")
    if not str(version).startswith("v3"):
        raise ValueError(
            f"{root} is a LeRobot {version} dataset; this course reads v3.0. Convert it with "
            "`python -m lerobot.scripts.convert_dataset_v21_to_v30` or record it again."
        )
    damaged = damaged_parquet_files(root)
    if damaged:
        raise damaged_dataset_error(root, damaged)
    try:
        return LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    except (DatasetGenerationError, pa.ArrowException, OSError) as error:
        damaged = damaged_parquet_files(root, read_all=True)
        if damaged:
            raise damaged_dataset_error(root, damaged) from error
        raise
