"""A killed ``lerobot-record`` and damaged parquet files: what survives, and what the course recovers.

The kill is real: ``lerobot-record`` runs in a subprocess with the simulator and gets SIGKILL in the
reset period after its third episode (so two are saved: it saves an episode after its reset), or in
its first episode. The damaged files are made from the synthetic dataset of
``dataset_fixtures``: truncated at half, or overwritten with zeros.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from course_lib.datasets import DamagedDatasetError, load_local_dataset, parquet_problem
from course_lib.salvage import StillRecording, salvage
from course_lib.salvage.thrift import ThriftReader, ThriftWriter

DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
SAVED_BEFORE_KILL = 2
RESET_CUE = "Reset the environment"


def recorder_environment() -> dict:
    return os.environ | {"HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def kill_lerobot_record(root: Path, cue: str, times: int = 1) -> str:
    """Run the real recorder (tiny camera, 1 s episodes and 2 s resets, a leader that holds still) and
    SIGKILL it as soon as it has announced ``cue`` ``times`` times; return its log."""
    log = root.with_suffix(".log")
    command = [
        str(Path(sys.executable).with_name("lerobot-record")), "--robot.type=so100_sim",
        "--robot.cameras={front: {type: so100_sim_camera, width: 64, height: 48}}",
        "--teleop.type=so100_slider_leader", "--dataset.repo_id=local/killed", f"--dataset.root={root}",
        "--dataset.single_task=pick the red cube and place it in the bin", "--dataset.num_episodes=20",
        "--dataset.episode_time_s=1", "--dataset.reset_time_s=2", "--dataset.push_to_hub=false",
        "--dataset.no_stamp=true", "--dataset.streaming_encoding=true", "--display_data=false",
        "--play_sounds=false",
    ]
    with log.open("w") as output:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT, env=recorder_environment())
        deadline = time.monotonic() + 240
        while log.read_text().count(cue) < times:
            assert process.poll() is None, f"lerobot-record ended before the kill:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"lerobot-record too slow:\n{log.read_text()[-3000:]}"
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    return log.read_text()


@pytest.fixture(scope="module")
def killed_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("killed") / "dataset"
    kill_lerobot_record(root, RESET_CUE, times=SAVED_BEFORE_KILL + 1)  # the episode just recorded is not saved yet
    return root


def copy_of(root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "dataset"
    shutil.copytree(root, copy)
    return copy


def run_salvage(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "course_lib.salvage", str(root)], capture_output=True, text=True,
                          env=recorder_environment(), timeout=300)


# ── What a killed lerobot-record leaves ─────────────────────────────────────────────────────


def test_the_kill_of_lerobot_record_leaves_a_footerless_data_file_and_no_episode_index(killed_root):
    assert "magic bytes not found" in parquet_problem(killed_root / DATA_FILE)
    assert not (killed_root / "meta/episodes").exists()
    assert parquet_problem(killed_root / "meta/tasks.parquet") is None
    with pytest.raises(FileNotFoundError) as error:
        load_local_dataset(killed_root)
    message = str(error.value)
    assert "missing meta/episodes" in message and f"python -m course_lib.salvage {killed_root}" in message
    assert "cannot complete" in message  # not the old advice to resume
    assert "hub" not in message.lower()


def test_the_kill_of_lerobot_record_is_salvaged_into_a_loadable_dataset(killed_root, tmp_path):
    root = copy_of(killed_root, tmp_path)
    original_data = (root / DATA_FILE).read_bytes()
    run = run_salvage(root)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"Salvaged {SAVED_BEFORE_KILL} episodes" in run.stdout
    dataset = load_local_dataset(root)
    assert dataset.num_episodes == SAVED_BEFORE_KILL
    assert dataset.meta.tasks.index.tolist() == ["pick the red cube and place it in the bin"]
    frames = dataset.hf_dataset.with_format("numpy")[:]
    assert frames["frame_index"][0] == 0 and len(frames["index"]) == dataset.meta.total_frames
    [kept] = list(tmp_path.glob("dataset.damaged-*"))  # nothing is deleted: the original lies aside
    assert (kept / DATA_FILE).read_bytes() == original_data


def test_a_kill_during_a_reset_loses_the_episode_just_recorded_and_salvage_says_so(killed_root, tmp_path):
    log = killed_root.with_suffix(".log").read_text()
    assert f"Recording episode {SAVED_BEFORE_KILL}" in log  # recorded in full, then killed in its reset
    run = run_salvage(copy_of(killed_root, tmp_path))
    assert f"Salvaged {SAVED_BEFORE_KILL} episodes" in run.stdout
    assert "a kill during the reset loses the episode just recorded too" in run.stdout


def test_a_kill_in_the_first_episode_says_nothing_was_saved_and_how_to_start_over(tmp_path):
    root = tmp_path / "dataset"
    kill_lerobot_record(root, "Recording episode 0")
    run = run_salvage(root)
    assert run.returncode == 1
    assert "nothing was saved" in run.stdout and "tasks.parquet" not in run.stdout
    assert f"rm -r '{root}'" in run.stdout and "FileExistsError" in run.stdout  # what lerobot-record says next
    assert sorted(tmp_path.iterdir()) == [root, root.with_suffix(".log")]


def test_a_kill_before_anything_is_recoverable_says_so_and_changes_nothing(killed_root, tmp_path):
    root = copy_of(killed_root, tmp_path)
    os.truncate(root / DATA_FILE, 100)  # not even the first episode's row group survives
    run = run_salvage(root)
    assert run.returncode == 1
    assert "Nothing can be salvaged" in run.stdout and "--resume=true" in run.stdout
    assert f"mv '{root}' '{root}.broken'" in run.stdout  # lerobot-record refuses the folder as it is
    assert sorted(tmp_path.iterdir()) == [root]


# ── A truncated and a zero-filled parquet file ──────────────────────────────────────────────


def damage(path: Path, how: str) -> None:
    if how == "truncated":
        os.truncate(path, path.stat().st_size // 2)
    else:
        path.write_bytes(bytes(path.stat().st_size))


@pytest.mark.parametrize("how", ["truncated", "zero-filled"])
@pytest.mark.parametrize("damaged", [DATA_FILE, EPISODES_FILE])
def test_a_truncated_and_a_zero_filled_parquet_file_are_named_with_the_fix(good_root, tmp_path, damaged, how):
    root = copy_of(good_root, tmp_path)
    damage(root / damaged, how)
    with pytest.raises(DamagedDatasetError) as error:
        load_local_dataset(root)
    message = str(error.value)
    assert damaged in message and "Restore" in message and f"python -m course_lib.salvage {root}" in message
    assert "hub" not in message.lower()


def test_damage_inside_a_file_with_its_footer_intact_is_named_too(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    path = root / DATA_FILE
    data = bytearray(path.read_bytes())
    data[8:600] = bytes(592)  # the first pages; the footer at the end still reads
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedDatasetError, match=DATA_FILE):
        load_local_dataset(root)


def test_salvage_keeps_the_episodes_before_a_truncation(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    total = load_local_dataset(root).num_episodes
    damage(root / DATA_FILE, "truncated")
    report = salvage(root)
    assert 0 < report.episodes < total
    assert load_local_dataset(root).num_episodes == report.episodes
    assert report.moved_to.is_dir()


def test_salvage_rebuilds_a_zero_filled_episode_index_from_the_data(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    expected = load_local_dataset(root).meta.episodes["length"]
    damage(root / EPISODES_FILE, "zero-filled")
    report = salvage(root)
    assert load_local_dataset(root).meta.episodes["length"] == expected
    assert report.episodes == len(expected)


def test_salvage_stops_at_the_first_episode_whose_video_is_cut(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    total = load_local_dataset(root).num_episodes
    video = root / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    os.truncate(video, int(video.stat().st_size * 0.6))
    damage(root / EPISODES_FILE, "zero-filled")
    report = salvage(root)
    assert 0 < report.episodes < total
    assert any("video frames are missing" in line for line in report.findings)
    assert load_local_dataset(root).num_episodes == report.episodes


def test_salvage_says_its_videos_are_encoded_again(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    damage(root / DATA_FILE, "truncated")
    assert "encoded again" in str(salvage(root))


def test_salvage_refuses_a_folder_that_a_recorder_still_writes_into(good_root, tmp_path):
    root = copy_of(good_root, tmp_path)
    damage(root / DATA_FILE, "truncated")
    hold_open = "import sys, time; f = open(sys.argv[1], 'ab'); print(flush=True); time.sleep(600)"
    holder = subprocess.Popen([sys.executable, "-c", hold_open, str(root / DATA_FILE)], stdout=subprocess.PIPE)
    try:
        holder.stdout.readline()  # the file is open
        with pytest.raises(StillRecording, match=f"pid {holder.pid}\\) has {DATA_FILE} open\\): stop the recorder"):
            salvage(root)
    finally:
        holder.kill()
        holder.wait()
    assert sorted(tmp_path.iterdir()) == [root]  # untouched


def test_salvage_leaves_a_dataset_that_loads_alone(good_root):
    report = salvage(good_root)
    assert not report.salvaged and report.moved_to is None


def test_the_thrift_codec_rewrites_a_parquet_footer_byte_for_byte():
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table({"x": [1.0, 2.0], "names": ["a", "b"]}), sink)
    data = sink.getvalue().to_pybytes()
    footer = data[-8 - int.from_bytes(data[-8:-4], "little") : -8]
    writer = ThriftWriter()
    writer.struct(ThriftReader(footer).struct())
    assert bytes(writer.out) == footer
