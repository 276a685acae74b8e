"""What survived a killed recording, and the new dataset written from it."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.utils.constants import DEFAULT_FEATURES
from lerobot.utils.utils import SuppressProgressBars

from course_lib.datasets import load_local_dataset, parquet_problem
from course_lib.salvage.parquet_footer import recover_row_groups

VIDEO_NOTE = (
    "The videos were decoded and encoded again by LeRobot's writer: the salvaged frames are close to the recorded "
    "ones, not identical (about 40 dB PSNR, measured on the course's recordings); the original videos are kept "
    "with the original files."
)
RECENT_S = 5.0  # where open files cannot be listed: a file changed this recently may still be being written

AVOID_IT_NEXT_TIME = (
    "To lose less next time: record in several shorter `lerobot-record` sessions and append each "
    "with `--resume=true` (a session that ends normally, or by Ctrl-C, Esc or q, is finalized), or "
    "use the course's fast recorder (`record_demonstrations`), which saves crash-safely after each "
    "episode."
)


@dataclass
class SalvageReport:
    """What was found, what was kept, and where the original folder now is."""

    root: Path
    salvaged: bool = False
    episodes: int = 0
    frames: int = 0
    moved_to: Path | None = None
    has_video: bool = False
    findings: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [f"Dataset {self.root}", *(f"  - {line}" for line in self.findings)]
        if self.salvaged:
            lines.append(f"Salvaged {self.episodes} episodes ({self.frames} frames) into a finalized dataset at "
                         f"{self.root}; the original files are kept at {self.moved_to}. Check it in notebook 03; "
                         f"append more with `lerobot-record ... --resume=true`.")
            if self.has_video:
                lines.append(VIDEO_NOTE)
        return "\n".join(lines)


class NothingToSalvage(RuntimeError):
    """Nothing could be recovered: the message says why, ``report`` what was found, and
    ``nothing_saved`` whether the recorder had saved nothing at all (then the folder holds nothing to lose)."""

    def __init__(self, reason: str, report: SalvageReport, nothing_saved: bool = False):
        super().__init__(reason)
        self.report = report
        self.nothing_saved = nothing_saved

    def how_to_start_over(self) -> str:
        """lerobot-record refuses a --dataset.root that exists, and cannot resume this one: what to do instead."""
        root = self.report.root
        clear = (f"delete the folder first: rm -r '{root}'" if self.nothing_saved
                 else f"move the folder aside first (mv '{root}' '{root}.broken') or delete it")
        return (f"lerobot-record refuses a --dataset.root that already exists (FileExistsError) and cannot resume this "
                f"one: to record into {root} again, {clear}; or give lerobot-record another --dataset.root.")


class StillRecording(ValueError):
    """A program still writes into the dataset's folder: salvaging it now would take it from under the recorder.

    A ``ValueError``, so the command line reports it in one line."""


def read_or_recover(path: Path, schema: pa.Schema) -> tuple[pa.Table | None, str]:
    """One data file's rows, and what happened to it, for the report."""
    try:
        return pq.read_table(path), "intact"
    except (pa.ArrowException, OSError) as error:
        problem = str(error)
    table = recover_row_groups(path, schema)
    if table is None:
        return None, f"unreadable ({problem}) and no complete row group in it; its episodes are lost"
    return table, f"unreadable ({problem}); {table.num_rows} frames recovered from its complete row groups"


def read_data(root: Path, features: dict, report: SalvageReport) -> pa.Table | None:
    """Every readable row of ``data/``, in file order, up to the first file with nothing readable."""
    schema = get_hf_features_from_features(features).arrow_schema
    tables = []
    for path in sorted(Path(root, "data").rglob("*.parquet")):
        table, outcome = read_or_recover(path, schema)
        report.findings.append(f"{path.relative_to(root)}: {outcome}")
        if table is None:
            break  # later files would leave a gap in the frame and video order
        tables.append(table)
    return pa.concat_tables(tables) if tables else None


def column(table: pa.Table, key: str, shape: tuple) -> np.ndarray:
    """One column as a ``(rows, *shape)`` array (LeRobot stores vectors as fixed-size lists)."""
    values = table.column(key).combine_chunks()
    while pa.types.is_fixed_size_list(values.type):
        values = values.flatten()
    return values.to_numpy(zero_copy_only=False).reshape(len(table), *shape)


def complete_episodes(table: pa.Table) -> list[tuple[int, int, int]]:
    """``(episode_index, first_row, end_row)`` of each episode whose frames run 0, 1, … without a gap."""
    table = table.sort_by("index")
    episodes = column(table, "episode_index", ())
    frame_index = column(table, "frame_index", ())
    starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]])
    ends = np.r_[starts[1:], len(episodes)]
    return [(int(episodes[s]), int(s), int(e)) for s, e in zip(starts, ends)
            if np.array_equal(frame_index[s:e], np.arange(e - s))]


def video_frames(root: Path, key: str) -> Iterator[np.ndarray]:
    """Frames of one camera across its video files in order, stopping at the first unreadable one."""
    for path in sorted(Path(root, "videos", key).rglob("*.mp4")):
        try:
            with av.open(str(path)) as container:
                for frame in container.decode(video=0):
                    yield frame.to_ndarray(format="rgb24")
        except (av.FFmpegError, OSError):
            return


# ── Writing what can be kept ────────────────────────────────────────────────────────────────


def load_survivors(root: Path, report: SalvageReport) -> tuple[dict, pd.DataFrame, pa.Table]:
    """info.json, the tasks and the data rows, or :class:`NothingToSalvage` naming what is missing."""
    try:
        info = json.loads(Path(root, "meta/info.json").read_text())
    except (OSError, ValueError) as error:
        raise NothingToSalvage(f"meta/info.json is unreadable ({error}): without it the features are unknown",
                               report) from error
    # JSON has no tuples, and LeRobot tells a scalar column from a list by `shape == (1,)`.
    info["features"] = {key: {**ft, "shape": tuple(ft["shape"])} for key, ft in info["features"].items()}
    if any(ft["dtype"] == "image" for ft in info["features"].values()):
        raise NothingToSalvage("this dataset stores images inside the parquet files (--dataset.video=false), "
                               "which salvage does not handle", report)
    report.findings.append(f"meta/info.json: {info['total_episodes']} episodes, {info['total_frames']} frames saved")
    leftovers = [p.name for p in [Path(root, "images"), *Path(root).glob("tmp*")] if any(p.rglob("*.*"))]
    if leftovers:
        report.findings.append(
            f"{', '.join(leftovers)}: frames of the last episode recorded, never saved; lost. lerobot-record saves an "
            f"episode only after its reset period, so a kill during the reset loses the episode just recorded too")
    if info["total_episodes"] == 0:
        raise NothingToSalvage("lerobot-record was stopped before it saved its first episode, so nothing was saved",
                               report, nothing_saved=True)
    if parquet_problem(Path(root, "meta/tasks.parquet"), read_all=True):
        raise NothingToSalvage("meta/tasks.parquet is missing or unreadable: the task of each frame is unknown",
                               report)
    tasks = pd.read_parquet(Path(root, "meta/tasks.parquet"))
    report.findings.append(f"meta/tasks.parquet: {len(tasks)} task(s)")
    episodes_dir = Path(root, "meta/episodes")
    report.findings.append("meta/episodes: " + ("present (not needed: rebuilt from the data)" if episodes_dir.exists()
                                                  else "missing (written only by finalize), rebuilt from the data"))
    table = read_data(root, info["features"], report)
    if table is None or table.num_rows == 0:
        raise NothingToSalvage("no data file holds a complete episode (the recording stopped before its first "
                               "save, or the damage took them all)", report)
    return info, tasks, table


def create_like(info: dict, root: Path, repo_id: str) -> LeRobotDataset:
    """An empty dataset with the damaged one's features, written as ``lerobot-record`` writes."""
    features = {key: ft for key, ft in info["features"].items() if key not in DEFAULT_FEATURES}
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    return LeRobotDataset.create(repo_id, info["fps"], features=features, root=root, robot_type=info.get("robot_type"),
                                 use_videos=has_video, streaming_encoding=has_video, encoder_threads=1)


def copy_episode(dataset: LeRobotDataset, rows: range, columns: dict, tasks: list[str], cameras: dict) -> bool:
    """Add one episode's frames and save it; False (and nothing saved) when a camera runs out of frames."""
    for row in rows:
        images = {key: next(frames, None) for key, frames in cameras.items()}
        if any(image is None for image in images.values()):
            dataset.clear_episode_buffer()
            return False
        dataset.add_frame({**{key: values[row] for key, values in columns.items()}, **images, "task": tasks[row]})
    dataset.save_episode()
    return True


def write_episodes(info: dict, tasks: pd.DataFrame, table: pa.Table, staging: Path, repo_id: str,
                   report: SalvageReport) -> None:
    """Copy each complete episode, in order, while every camera still has its frames."""
    table = table.sort_by("index")
    features = {key: ft for key, ft in info["features"].items() if key not in DEFAULT_FEATURES}
    cameras = {key: video_frames(report.root, key) for key, ft in features.items() if ft["dtype"] == "video"}
    report.has_video = bool(cameras)
    columns = {key: column(table, key, ft["shape"]) for key, ft in features.items() if ft["dtype"] != "video"}
    task_of = {int(index): task for task, index in tasks["task_index"].items()}
    frame_tasks = [task_of[int(index)] for index in column(table, "task_index", ())]
    dataset = create_like(info, staging, repo_id)
    with SuppressProgressBars():
        for episode, start, end in complete_episodes(table):
            if not copy_episode(dataset, range(start, end), columns, frame_tasks, cameras):
                report.findings.append(f"episode {episode} and any later: their video frames are missing; lost")
                break
            report.episodes += 1
            report.frames += end - start
    dataset.finalize()


def writers(root: Path) -> list[str]:
    """Other processes with a file in ``root`` open (Linux's ``/proc``), as ``name (pid N) has FILE open``.

    A recorder keeps its data file open for its whole session, reset periods included. Where open
    files cannot be listed, a file changed in the last :data:`RECENT_S` seconds counts instead.
    """
    if not Path("/proc/self/fd").is_dir():
        return _recently_changed(root)
    return [f"{_command_name(fd_dir.parent)} (pid {fd_dir.parent.name}) has {path.relative_to(root)} open"
            for fd_dir in Path("/proc").glob("[0-9]*/fd") if fd_dir.parent.name != str(os.getpid())
            if (path := _first_open_file(fd_dir, root)) is not None]


def _first_open_file(fd_dir: Path, root: Path) -> Path | None:
    try:
        for fd in fd_dir.iterdir():
            if (target := Path(os.readlink(fd))).is_relative_to(root):
                return target
    except OSError:  # another user's process, or one that has just ended
        return None
    return None


def _command_name(process: Path) -> str:
    """``lerobot-record`` for LeRobot's commands (they run as ``python .../lerobot-record``), else the program."""
    try:
        arguments = process.joinpath("cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "a process"
    return next((Path(argument).name for argument in arguments if "lerobot-" in argument), Path(arguments[0]).name)


def _recently_changed(root: Path) -> list[str]:
    ages = {path: time.time() - path.stat().st_mtime for path in root.rglob("*")}
    return [f"{path.relative_to(root)} changed {age:.0f} s ago" for path, age in ages.items() if age < RECENT_S][:1]


def salvage(root: Path) -> SalvageReport:
    """Rebuild a loadable dataset at ``root`` from what survived; keep the original aside.

    Raises :class:`NothingToSalvage` (leaving ``root`` untouched) when no episode can be kept, and
    :class:`StillRecording` while a recorder still writes into ``root``.
    """
    root = Path(root).resolve()
    report = SalvageReport(root)
    if not root.is_dir():
        raise NothingToSalvage("there is no such folder", report)
    if busy := writers(root):
        raise StillRecording(f"{root} is still being written ({busy[0]}): stop the recorder first (Ctrl-C, Esc "
                             f"or q end lerobot-record properly, and the dataset then needs no salvage)")
    try:
        load_local_dataset(root)
        report.findings.append("it loads as it is: nothing to salvage")
        return report
    except (OSError, ValueError) as error:  # missing or damaged files, or a fall-back to the Hub
        report.findings.append(f"it does not load ({type(error).__name__}); looking at each file")
    info, tasks, table = load_survivors(root, report)
    staging = root.with_name(root.name + ".salvage-partial")
    shutil.rmtree(staging, ignore_errors=True)  # only ever a previous, failed run of this command
    try:
        write_episodes(info, tasks, table, staging, f"local/{root.name}", report)
        if report.episodes == 0:
            raise NothingToSalvage("no episode has both complete data rows and complete video frames", report)
        load_local_dataset(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    report.moved_to = root.with_name(f"{root.name}.damaged-{time.strftime('%Y%m%d-%H%M%S')}")
    root.rename(report.moved_to)
    staging.rename(root)
    report.salvaged = True
    return report
