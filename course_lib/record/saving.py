"""Kill-safe saving: after every episode, a dataset that loads, whenever the process is killed.

LeRobot writes its parquet footers only in ``finalize()``, so each episode is saved, finalized
and the dataset reopened; a snapshot of ``meta/`` taken before the save (:func:`begin_save`) lets
:func:`repair_interrupted_save` roll back a save killed half-way. Every step costs the same for
the 1st and the 1000th episode.
"""

from __future__ import annotations

import errno
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import datasets
from lerobot.datasets import LeRobotDataset, dataset_metadata
from lerobot.utils.utils import SuppressProgressBars

from course_lib.record.config import RecordConfig, encoding_options
from course_lib.scheduling import normal_priority


SNAPSHOT = ".course_save_snapshot"
# The folders a save only ever adds files to (every save after a reopen starts new files), as
# opposed to the files directly in meta/ (info.json, stats.json, tasks.parquet), which it rewrites.
APPENDED_FOLDERS = ("data", "meta/episodes", "videos/*")


def file_number(path: Path) -> tuple[int, int]:
    """(chunk, file) of a LeRobot v3 file such as ``data/chunk-000/file-012.parquet``."""
    return int(path.parent.name.removeprefix("chunk-")), int(path.stem.removeprefix("file-"))


def appended_folders(root: Path) -> list[Path]:
    return [folder for pattern in APPENDED_FOLDERS for folder in root.glob(pattern) if folder.is_dir()]


def numbered_files(folder: Path) -> list[Path]:
    return [path for path in folder.glob("chunk-*/file-*") if path.is_file()]


def newest_file(folder: Path) -> str | None:
    """The newest file of an appended folder, looking only in its newest chunk (at most 1000 files)."""
    chunks = [chunk for chunk in folder.glob("chunk-*") if chunk.is_dir()]
    if not chunks:
        return None
    newest_chunk = max(chunks, key=lambda chunk: int(chunk.name.removeprefix("chunk-")))
    files = [path for path in newest_chunk.glob("file-*") if path.is_file()]
    return str(max(files, key=file_number).relative_to(folder)) if files else None


def begin_save(root: Path) -> None:
    """Before saving an episode, remember the dataset as it is: the files in meta/ and the newest file of each folder.

    The work is the same for the 1st and the 1000th episode: a save rewrites only the few files
    directly in meta/, and everything else it writes is a new file numbered after the newest one.
    The snapshot is written under a temporary name and renamed when complete, so a snapshot that
    exists is always whole.
    """
    staging = root / f"{SNAPSHOT}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "meta").mkdir(parents=True)
    for path in (root / "meta").iterdir():
        if path.is_file():
            shutil.copy2(path, staging / "meta" / path.name)
    newest = {str(folder.relative_to(root)): newest_file(folder) for folder in appended_folders(root)}
    (staging / "newest.json").write_text(json.dumps(newest))
    staging.rename(root / SNAPSHOT)


def end_save(root: Path) -> None:
    done = root / f"{SNAPSHOT}.done"
    (root / SNAPSHOT).rename(done)  # one atomic step marks the save as complete
    shutil.rmtree(done)


def repair_interrupted_save(root: Path) -> bool:
    """Undo a save that was killed half-way: restore meta/'s files, delete the files it added.

    Also removes what a killed episode leaves behind (temporary frames and video fragments).
    Returns whether a save had to be rolled back.
    """
    for leftover in [root / "images", root / f"{SNAPSHOT}.partial", root / f"{SNAPSHOT}.done", *root.glob("tmp*")]:
        shutil.rmtree(leftover, ignore_errors=True)
    snapshot = root / SNAPSHOT
    if not snapshot.is_dir():
        return False
    newest = json.loads((snapshot / "newest.json").read_text())
    for folder in appended_folders(root):
        kept = newest.get(str(folder.relative_to(root)))
        for path in numbered_files(folder):
            if kept is None or file_number(path) > file_number(Path(kept)):
                path.unlink()
    for path in (root / "meta").iterdir():
        if path.is_file():
            path.unlink()
    for path in (snapshot / "meta").iterdir():
        shutil.copy2(path, root / "meta" / path.name)
    shutil.rmtree(snapshot)
    return True


def last_episode_only(dataset: LeRobotDataset) -> Callable[[Path], datasets.Dataset]:
    """A stand-in for LeRobot's ``load_episodes`` that returns only the episode just saved.

    Appending needs nothing else from the episode metadata: where the last episode's frames,
    files and videos end. The values come from memory, as LeRobot has just written them.
    """
    saved = dataset.meta.latest_episode
    row = {key: values[0] for key, values in saved.items() if not key.startswith("stats/")}
    return lambda root: datasets.Dataset.from_list([row])


def reopen(dataset: LeRobotDataset, config: RecordConfig) -> LeRobotDataset:
    """``LeRobotDataset.resume`` after a save, without re-reading every saved episode's metadata.

    ``resume`` reads the metadata of all episodes, and each save after a resume starts a new
    metadata file, so every reopen read one file more than the last: 0.12 s after one episode,
    about 1 s after forty. Handing it only the last episode keeps the cost of a save flat.
    """
    with mock.patch.object(dataset_metadata, "load_episodes", last_episode_only(dataset)):
        return LeRobotDataset.resume(config.repo_id, root=config.root, **encoding_options(config))


def save_episode_safely(dataset: LeRobotDataset, config: RecordConfig) -> LeRobotDataset:
    """Save and finalize, then reopen: a kill at any moment leaves a dataset that loads.

    LeRobot keeps its parquet files open while recording and writes their footers only in
    ``finalize()``; a dataset killed before that cannot be loaded. Finalizing after every episode
    costs a fraction of a second and bounds the loss to the episode in progress; the snapshot
    around the save covers a kill during the save itself.
    """
    begin_save(config.root)
    try:
        with SuppressProgressBars():  # one bar per saved episode would drown the recorder's own
            dataset.save_episode()
        dataset.finalize()
        end_save(config.root)
        normal_priority()  # encoding the episode's video may have made this thread real-time
    except OSError as error:
        if error.errno == errno.ENOSPC:
            raise OSError(error.errno, f"disk full while saving episode {dataset.num_episodes} to {config.root}; the "
                                       f"episodes saved before it are intact. Free space, then record again with "
                                       f"resume=True.") from error
        raise
    return reopen(dataset, config)
