"""Saving an episode costs the same work for the 1st and the 40th: no step grows with the dataset.

The checks count files and bytes, never seconds: the machine's load must not decide a test.
"""

import os
import subprocess
import sys
from pathlib import Path

from course_lib.record import loop as record_loop
from course_lib.record import saving as record_saving
from course_lib.datasets import load_local_dataset, validate_episodes
from course_lib.record import SNAPSHOT, RecordConfig, record_demonstrations


def small_config(root, **overrides) -> RecordConfig:
    settings = dict(image_height=48, image_width=64, cameras=("front",), num_episodes=5, perturbation_rate=0.0)
    return RecordConfig(root=root, **(settings | overrides))


def file_states(root: Path) -> dict[str, tuple[int, int]]:
    """(size, modification time) of every file of the dataset, by relative path.

    Left out: the snapshot, and the temporary folders the streaming encoder writes the episode into.
    """
    files = (path for path in root.rglob("*") if path.is_file())
    return {str(path.relative_to(root)): (path.stat().st_size, path.stat().st_mtime_ns) for path in files
            if not path.relative_to(root).parts[0].startswith((SNAPSHOT, "tmp"))}


def test_each_save_snapshots_the_same_few_files_and_adds_the_same_number_of_new_ones(tmp_path, monkeypatch):
    root = tmp_path / "d"
    snapshots, saves = [], []
    begin_save, save_episode_safely = record_saving.begin_save, record_saving.save_episode_safely

    def measured_begin_save(dataset_root):
        begin_save(dataset_root)
        copied = [path for path in (dataset_root / SNAPSHOT).rglob("*") if path.is_file()]
        snapshots.append((sorted(path.name for path in copied), sum(path.stat().st_size for path in copied)))

    def measured_save(dataset, config):
        before = file_states(root)
        reopened = save_episode_safely(dataset, config)
        after = file_states(root)
        saves.append(({name for name in after if name not in before},
                      {name for name in before if after.get(name) != before[name]}))
        return reopened

    monkeypatch.setattr(record_saving, "begin_save", measured_begin_save)
    monkeypatch.setattr(record_loop, "save_episode_safely", measured_save)
    record_demonstrations(small_config(root), progress=False)

    assert len(snapshots) == len(saves) == 5
    later = snapshots[1:]  # from the 2nd episode on, both tasks exist and every meta file is there
    assert all(names == later[0][0] for names, _ in later), later
    assert max(size for _, size in later) - min(size for _, size in later) < 1024, later
    added, changed = zip(*saves)
    meta_files = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}  # the first save creates some
    assert [len(files - meta_files) for files in added] == [3] * 5  # one data, episode-metadata and video file
    assert all(files <= meta_files for files in changed), changed  # earlier episodes' files untouched
    assert validate_episodes(load_local_dataset(root), n=5).ok


def test_reopening_after_a_save_reads_no_saved_episode_metadata(tmp_path, monkeypatch):
    from lerobot.datasets import dataset_metadata

    load_episodes, loads = dataset_metadata.load_episodes, []

    def counted_load_episodes(dataset_root):
        loads.append(dataset_root)
        return load_episodes(dataset_root)

    monkeypatch.setattr(dataset_metadata, "load_episodes", counted_load_episodes)
    record_demonstrations(small_config(tmp_path / "d", num_episodes=3), progress=False)
    assert loads == []
    record_demonstrations(small_config(tmp_path / "d", num_episodes=2, resume=True), progress=False)
    assert len(loads) == 1  # opening the dataset to resume it, once per session


KILLED_BEFORE_FINALIZE = """
import os, sys
from lerobot.datasets import LeRobotDataset
from course_lib.record import RecordConfig, record_demonstrations

finalize, saves = LeRobotDataset.finalize, []

def killed_on_the_third_save(self):
    saves.append(1)
    if len(saves) == 3:  # the episode's data and video are written, its parquet files not yet closed
        os._exit(9)
    finalize(self)

LeRobotDataset.finalize = killed_on_the_third_save
record_demonstrations(RecordConfig(root=sys.argv[1], num_episodes=5, image_height=48, image_width=64,
                                   cameras=("front",), perturbation_rate=0.0), progress=False)
"""


def test_a_kill_between_save_and_finalize_loses_only_that_episode(tmp_path):
    root = tmp_path / "d"
    killed = subprocess.run([sys.executable, "-c", KILLED_BEFORE_FINALIZE, str(root)], env=os.environ,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300)
    assert killed.returncode == 9, killed.stderr[-2000:]
    assert record_saving.repair_interrupted_save(root)
    dataset = load_local_dataset(root)
    assert dataset.num_episodes == 2
    videos = {str(path.relative_to(root)) for path in root.glob("videos/*/chunk-*/file-*")}
    assert videos == {str(dataset.meta.get_video_file_path(index, "observation.images.front")) for index in (0, 1)}
    report = record_demonstrations(small_config(root, num_episodes=1, resume=True), progress=False)
    assert report.total_episodes == 3
    assert validate_episodes(load_local_dataset(root), n=3).ok
