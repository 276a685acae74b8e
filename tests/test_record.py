"""The fast recorder writes valid LeRobot datasets, filters failures and survives interruptions."""

import errno
import os
import queue
import signal
import subprocess
import sys
import time

import pytest

from course_lib.datasets import load_local_dataset, validate_episodes
from course_lib.record import (
    RecordConfig,
    dataset_features,
    lerobot_record_command,
    make_robot,
    record_demonstrations,
)

SMALL = dict(image_height=48, image_width=64)


def small_config(root, **overrides) -> RecordConfig:
    return RecordConfig(root=root, **(SMALL | dict(num_episodes=2, perturbation_rate=0.0) | overrides))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "dataset"
    report = record_demonstrations(small_config(root, num_episodes=2), progress=False)
    return root, report


def test_recording_makes_a_lerobot_dataset_with_robot_features(recorded):
    root, report = recorded
    dataset = load_local_dataset(root)
    assert dataset.num_episodes == report.kept == report.total_episodes == 2
    assert dataset.meta.robot_type == "so100_sim"
    expected = dataset_features(make_robot(small_config(root)), privileged_state=False)
    assert {k: tuple(v["shape"]) for k, v in expected.items()} == {
        k: tuple(dataset.meta.features[k]["shape"]) for k in expected
    }
    assert dataset.meta.features["observation.images.front"]["dtype"] == "video"


def test_colours_alternate_so_both_tasks_are_recorded(recorded):
    dataset = load_local_dataset(recorded[0])
    assert set(dataset.meta.tasks.index) == {
        "pick the red cube and place it in the bin", "pick the blue cube and place it in the bin"}


def test_recorded_episodes_pass_validation(recorded):
    report = validate_episodes(load_local_dataset(recorded[0]), n=2)
    assert report.ok, str(report)


def test_spoiled_attempts_are_detected_and_discarded(tmp_path):
    report = record_demonstrations(small_config(tmp_path / "d", num_episodes=1, perturbation_rate=0.9, cameras=()),
                                   progress=False)
    assert report.kept == 1
    assert report.perturbed >= 1 and sum(report.discarded.values()) >= 1
    assert set(report.discarded) <= {"missed_grasp", "dropped_cube"}


def test_an_episode_whose_encoder_dropped_a_frame_is_discarded(tmp_path, monkeypatch):
    import logging

    from lerobot.datasets.video_utils import StreamingVideoEncoder

    feed_frame, calls = StreamingVideoEncoder.feed_frame, []

    def drop_the_first_frame(self, video_key, image):
        calls.append(video_key)
        if len(calls) == 1:  # what LeRobot logs when its queue stays full
            logging.getLogger("lerobot.datasets.video_utils").warning(
                f"Encoder queue full for {video_key}, dropped 1 frame(s).")
            return
        feed_frame(self, video_key, image)

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", drop_the_first_frame)
    report = record_demonstrations(small_config(tmp_path / "d", num_episodes=1), progress=False)
    assert report.kept == 1 and report.discarded == {"dropped_frames": 1}
    assert validate_episodes(load_local_dataset(tmp_path / "d"), n=1).ok


def test_existing_dataset_without_resume_is_refused_and_untouched(recorded):
    root, _ = recorded
    with pytest.raises(FileExistsError, match="resume=True"):
        record_demonstrations(small_config(root), progress=False)
    assert load_local_dataset(root).num_episodes == 2


def test_resume_appends_and_mismatched_features_are_refused(tmp_path):
    root = tmp_path / "d"
    record_demonstrations(small_config(root, num_episodes=1, cameras=("front",)), progress=False)
    report = record_demonstrations(small_config(root, num_episodes=1, cameras=("front",), resume=True), progress=False)
    assert report.total_episodes == 2
    with pytest.raises(ValueError, match="other features"):
        record_demonstrations(small_config(root, num_episodes=1, cameras=("front",), image_width=80, resume=True),
                              progress=False)
    assert load_local_dataset(root).num_episodes == 2


def test_unwritable_workspace_is_a_clear_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="COURSE_WORKSPACE"):
        record_demonstrations(small_config(blocker / "sub" / "d"), progress=False)


def test_disk_full_keeps_earlier_episodes(tmp_path, monkeypatch):
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "d"
    record_demonstrations(small_config(root, num_episodes=1, cameras=("front",)), progress=False)

    def disk_full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(LeRobotDataset, "save_episode", disk_full)
    with pytest.raises(OSError, match="intact"):
        record_demonstrations(small_config(root, num_episodes=1, cameras=("front",), resume=True), progress=False)
    monkeypatch.undo()
    assert load_local_dataset(root).num_episodes == 1


def test_camera_without_frame_is_a_clear_error(tmp_path, monkeypatch):
    from course_lib.sim import SO100Sim

    monkeypatch.setattr(SO100Sim, "render", lambda self, camera, h, w: None)
    with pytest.raises(RuntimeError, match="returned no frame"):
        record_demonstrations(small_config(tmp_path / "d", num_episodes=1), progress=False)


def test_lerobot_record_command_needs_a_task(tmp_path):
    from course_lib.config import CourseConfig

    with pytest.raises(ValueError, match="task string is required"):
        lerobot_record_command(CourseConfig(), tmp_path, "local/x", task=" ", num_episodes=1)


def test_hardware_switch_changes_only_the_robot_and_leader_flags(tmp_path):
    from course_lib.config import CourseConfig

    task = "pick the red cube and place it in the bin"
    sim = lerobot_record_command(CourseConfig(), tmp_path, "local/x", task, num_episodes=2)
    real = lerobot_record_command(CourseConfig(hardware=True, robot_port="/dev/ttyACM1", leader_port="/dev/ttyACM0"),
                                  tmp_path, "local/x", task, num_episodes=2)
    assert "--robot.type=so100_sim" in sim and "--robot.type=so100_follower" in real
    assert "--teleop.port=/dev/ttyACM0" in real and "--dataset.push_to_hub=false" in real
    dataset_flags = [flag for flag in sim if flag.startswith(("--dataset.", "--resume"))]
    assert dataset_flags == [flag for flag in real if flag.startswith(("--dataset.", "--resume"))]
    with pytest.raises(ValueError, match="COURSE_LEADER_PORT"):
        lerobot_record_command(CourseConfig(hardware=True, robot_port="/dev/ttyACM1"), tmp_path, "local/x", task, 2)


def test_a_save_killed_half_way_is_rolled_back_on_resume(tmp_path):
    from course_lib.record import begin_save

    root = tmp_path / "d"
    record_demonstrations(small_config(root, num_episodes=1, cameras=("front",)), progress=False)
    begin_save(root)  # what the recorder does before saving; then the "kill" leaves a torn save:
    (root / "meta" / "info.json").write_text('{"codebase_version": "v3.0", "trunc')
    (root / "data" / "chunk-000" / "file-999.parquet").write_bytes(b"half a file")
    report = record_demonstrations(small_config(root, num_episodes=1, cameras=("front",), resume=True), progress=False)
    assert report.total_episodes == 2
    assert not (root / "data" / "chunk-000" / "file-999.parquet").exists()
    assert validate_episodes(load_local_dataset(root), n=2).ok


def test_ensure_demonstrations_records_only_what_is_missing(tmp_path):
    from course_lib.config import CourseConfig
    from course_lib.record import ensure_demonstrations

    course = CourseConfig(scale="smoke", workspace=tmp_path)
    root, first = ensure_demonstrations(course, progress=False)
    assert first.total_episodes == course.sizes.record_episodes
    assert "observation.environment_state" in load_local_dataset(root).meta.features
    _, second = ensure_demonstrations(course, progress=False)
    assert second is None  # nothing to do: the dataset is complete


def test_the_single_task_dataset_has_its_own_size():
    from course_lib.config import CourseConfig
    from course_lib.record import course_record_config

    course = CourseConfig(scale="workshop")
    both, red = course_record_config(course), course_record_config(course, colors=("red",))
    assert both.num_episodes == course.sizes.record_episodes and both.colors == ("red", "blue")
    assert red.num_episodes == course.sizes.single_task_episodes and red.root.name == "so100_sim_pick_red_workshop"


RECORD_FOREVER = """
import sys
from course_lib.record import RecordConfig, record_demonstrations
record_demonstrations(RecordConfig(root=sys.argv[1], num_episodes=1000, image_height=48, image_width=64,
                                   cameras=("front",), resume=True), progress=False)
"""


def saved_episode_files(root) -> int:
    folder = root / "meta" / "episodes"
    return len(list(folder.rglob("*.parquet"))) if folder.is_dir() else 0


def test_killed_recorder_loses_at_most_the_current_episode_and_resumes(tmp_path):
    root = tmp_path / "d"
    recorder = subprocess.Popen([sys.executable, "-c", RECORD_FOREVER, str(root)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ)
    deadline = time.monotonic() + 240
    while saved_episode_files(root) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # now well inside the next episode
    recorder.send_signal(signal.SIGKILL)
    recorder.wait()
    report = record_demonstrations(small_config(root, num_episodes=1, cameras=("front",), resume=True), progress=False)
    assert report.total_episodes >= 3  # at least the two saved before the kill, plus the new one
    assert validate_episodes(load_local_dataset(root), n=3).ok


def test_teleop_recorder_records_what_the_sliders_command(tmp_path):
    from course_lib.record import TeleopRecorder
    from course_lib.teleoperators import SO100SliderLeader, SO100SliderLeaderConfig

    leader = SO100SliderLeader(SO100SliderLeaderConfig())
    recorder = TeleopRecorder(small_config(tmp_path / "teleop", num_episodes=1, cameras=("front",)), leader)
    recorder.start()
    for pan in (10.0, 20.0, 30.0):  # a learner dragging the shoulder_pan slider
        time.sleep(0.3)
        leader.set_targets({"shoulder_pan.pos": pan})
    time.sleep(0.3)
    assert recorder.latest_frame.shape == (48, 64, 3)
    assert recorder.stop(save_anyway=True)
    frames = load_local_dataset(tmp_path / "teleop").hf_dataset["action"]
    assert [round(float(a[0])) for a in frames][-1] == 30


def spy_on_resets(monkeypatch) -> list[dict]:
    """Record the keyword arguments of every SO100Sim.reset the recorder makes."""
    from course_lib.sim import SO100Sim

    reset, calls = SO100Sim.reset, []

    def spying_reset(self, *args, **kwargs):
        calls.append(kwargs)
        return reset(self, *args, **kwargs)

    monkeypatch.setattr(SO100Sim, "reset", spying_reset)
    return calls


def test_distractors_put_the_target_and_one_other_cube_on_the_table(tmp_path, monkeypatch):
    resets = spy_on_resets(monkeypatch)
    config = small_config(tmp_path / "d", num_episodes=2, cameras=(), colors=("green", "red"),
                          distractor_colors=("red", "yellow", "purple"))
    report = record_demonstrations(config, progress=False)
    assert report.kept == 2
    recorder_resets = [call for call in resets if call.get("cubes")]
    tables = [call["cubes"] for call in recorder_resets]
    assert [cubes[0] for cubes in tables] == [call["cube_color"] for call in recorder_resets]
    assert all(len(cubes) == 2 and cubes[1] in {"red", "yellow", "purple"} - {cubes[0]} for cubes in tables)
    assert {cubes[0] for cubes in tables} == {"green", "red"}
    assert set(load_local_dataset(tmp_path / "d").meta.tasks.index) == {
        "pick the green cube and place it in the bin", "pick the red cube and place it in the bin"}


def test_without_distractors_the_scenes_are_drawn_as_before(tmp_path, monkeypatch):
    resets = spy_on_resets(monkeypatch)
    from course_lib.sim.look import Look

    record_demonstrations(small_config(tmp_path / "d", num_episodes=1, cameras=()), progress=False)
    # Only the recorder gives a look (SO100Sim's constructor gives none, the robot's own reset None unless it
    # randomizes): the default table, as the scene file looks, as in every dataset recorded before.
    recorder_resets = [call for call in resets if call.get("look") is not None]
    assert len(recorder_resets) == 1 and set(recorder_resets[0]) == {"seed", "cube_color", "cubes", "look"}
    assert recorder_resets[0]["cubes"] is None and recorder_resets[0]["look"] == Look()


@pytest.mark.parametrize("colors, distractors, problem", [
    (("red",), ("pink",), "unknown cube colours"),
    (("red",), ("red",), "leave no distractor"),
    (("red",), (), "no colour given"),
    (("teal",), None, "unknown cube colours"),
])
def test_bad_distractor_colours_are_refused_before_recording(tmp_path, colors, distractors, problem):
    with pytest.raises(ValueError, match=problem):
        small_config(tmp_path / "d", colors=colors, distractor_colors=distractors)


def test_the_default_course_datasets_keep_their_names_with_more_colours():
    from course_lib.config import CourseConfig
    from course_lib.record import course_record_config
    from course_lib.sim.scene import CUBE_COLORS, DEFAULT_CUBES

    course = CourseConfig(scale="workshop")
    assert len(CUBE_COLORS) > len(DEFAULT_CUBES)
    default = course_record_config(course)
    assert default.colors == DEFAULT_CUBES and default.distractor_colors is None
    assert default.root.name == "so100_sim_pick_place_workshop"
    assert course_record_config(course, colors=("blue", "red")).num_episodes == course.sizes.record_episodes


class SlowEncoderQueue(queue.Queue):
    """A one-frame encoder queue whose encoder stalls for 0.3 s every 20 frames, as on a starved CPU."""

    def __init__(self, maxsize: int = 0):
        super().__init__(maxsize=1)
        self.taken = 0

    def get(self, *args, **kwargs):
        self.taken += 1
        if self.taken % 20 == 0:
            time.sleep(0.3)  # LeRobot drops a frame when its queue stays full for 0.1 s
        return super().get(*args, **kwargs)


def test_a_stalling_encoder_slows_recording_down_but_loses_no_frame(tmp_path, monkeypatch, caplog):
    from types import SimpleNamespace

    import av
    from lerobot.datasets import video_utils

    monkeypatch.setattr(video_utils, "queue", SimpleNamespace(Queue=SlowEncoderQueue, Empty=queue.Empty,
                                                              Full=queue.Full))
    root = tmp_path / "d"
    report = record_demonstrations(small_config(root, num_episodes=1, cameras=("front",)), progress=False)
    assert report.kept == 1 and report.discarded == {}
    assert not [record for record in caplog.records if "dropped" in record.getMessage()]
    dataset = load_local_dataset(root)
    with av.open(str(root / dataset.meta.get_video_file_path(0, "observation.images.front"))) as video:
        decoded = sum(1 for _ in video.decode(video=0))
    assert decoded == dataset.meta.total_frames == report.frames
