"""lerobot-record with the simulated arm and the expert leader: whole, distinct demonstrations.

The issue: below 30 Hz the expert (counting frames) and lerobot-record (counting seconds) fell
out of step, and a resumed recording replayed the first scenes. Here lerobot-record's own
``record()`` runs in this process, with a camera slowed down to make the loop miss its fps, then
resumes; and a recording made the old, desynchronised way shows what validation now refuses.
"""

import sys
import time

import pytest
from lerobot.datasets import LeRobotDataset

from course_lib.config import CourseConfig
from course_lib.datasets import load_local_dataset, validate_episodes
from course_lib.record import add_frame, dataset_features, lerobot_record_command
from course_lib.robots import SimCameraConfig, SO100SimRobot, SO100SimRobotConfig
from course_lib.robots.so100_sim import SimCamera
from course_lib.sim import task_for
from course_lib.teleoperators import SO100ExpertLeader, SO100ExpertLeaderConfig
from course_lib.teleoperators.sim_leaders import MIN_EPISODE_TIME_S

TASK = task_for("red")
SLOW_CAMERA_S = 0.045  # with rendering and encoding, the loop runs at about 15-20 Hz instead of 30


def run_lerobot_record(monkeypatch, tmp_path, root, num_episodes: int, resume: bool) -> None:
    """``lerobot-record`` exactly as a learner types it, run in-process by its own entry point."""
    from lerobot.scripts.lerobot_record import record

    command = lerobot_record_command(CourseConfig(), root, "local/sync_test", TASK, num_episodes=num_episodes,
                                     episode_time_s=MIN_EPISODE_TIME_S, reset_time_s=1.0, cameras=("front",),
                                     image_height=96, image_width=128, resume=resume)
    calibration = [f"--robot.calibration_dir={tmp_path / 'calibration'}",
                   f"--teleop.calibration_dir={tmp_path / 'calibration'}"]
    monkeypatch.setattr(sys, "argv", [*command, *calibration])
    record()


def test_slow_lerobot_record_then_resume_gives_whole_distinct_demonstrations(tmp_path, monkeypatch):
    render = SimCamera.read
    monkeypatch.setattr(SimCamera, "read", lambda self: (time.sleep(SLOW_CAMERA_S), render(self))[1])
    root = tmp_path / "dataset"
    run_lerobot_record(monkeypatch, tmp_path, root, num_episodes=2, resume=False)
    run_lerobot_record(monkeypatch, tmp_path, root, num_episodes=1, resume=True)
    dataset = load_local_dataset(root)
    assert dataset.num_episodes == 3 and dataset.meta.robot_type == "so100_sim"
    assert dataset[0]["observation.images.front"].shape == (3, 96, 128) and dataset[0]["task"] == TASK
    lengths = dataset.meta.episodes["length"]
    assert max(lengths) < 0.9 * MIN_EPISODE_TIME_S * 30, f"the loop should have run slow: {lengths} frames"
    report = validate_episodes(dataset, n=3)
    assert report.ok, str(report)


def test_a_resumed_command_continues_the_scene_seeds(good_root, tmp_path):
    course = CourseConfig()
    fresh = lerobot_record_command(course, tmp_path / "new", "local/x", TASK, num_episodes=2)
    resumed = lerobot_record_command(course, good_root, "local/x", TASK, num_episodes=2, resume=True)
    assert f"--robot.seed={course.seed}" in fresh
    assert f"--robot.seed={course.seed + 6}" in resumed, "the 6 recorded episodes used the seeds before"
    with pytest.raises(FileNotFoundError, match="no dataset at"):
        lerobot_record_command(course, tmp_path / "new", "local/x", TASK, num_episodes=2, resume=True)


def test_a_command_with_too_short_episodes_is_refused(tmp_path):
    with pytest.raises(ValueError, match=f"at least {MIN_EPISODE_TIME_S}"):
        lerobot_record_command(CourseConfig(), tmp_path, "local/x", TASK, num_episodes=1, episode_time_s=2)


def record_out_of_step(root, episode_frames: int, leader_episode_calls: int) -> LeRobotDataset:
    """Two episodes recorded while the leader's periods follow its own count, as before the fix.

    The recorder keeps ``episode_frames`` per episode and makes 10 unrecorded reset calls in
    between; the leader performs for ``leader_episode_calls`` calls and resets for 10.
    """
    robot = SO100SimRobot(SO100SimRobotConfig(cameras={"front": SimCameraConfig(width=128, height=96)}, seed=0,
                                              real_time=False, calibration_dir=root.parent / "calibration"))
    leader = SO100ExpertLeader(SO100ExpertLeaderConfig())
    dataset = LeRobotDataset.create("local/desynced", 30, features=dataset_features(robot, False), root=root,
                                    robot_type=robot.name, use_videos=True)
    robot.connect()
    leader.connect()
    calls = 0
    for _ in range(2):
        for recorded in [True] * episode_frames + [False] * 10:
            if calls % (leader_episode_calls + 10) == leader_episode_calls:
                leader.begin_reset()
            elif calls % (leader_episode_calls + 10) == 0:
                leader.begin_episode()
            observation = robot.get_observation()
            action = leader.get_action()
            robot.send_action(action)
            if recorded:
                add_frame(dataset, observation, action, TASK)
            calls += 1
        dataset.save_episode()
    leader.disconnect()
    robot.disconnect()
    dataset.finalize()
    return load_local_dataset(root)


def test_validation_refuses_a_desynchronised_recording(tmp_path):
    """Episode 0 is cut mid-task; episode 1 starts with its tail, then the scene is re-laid under it."""
    report = validate_episodes(record_out_of_step(tmp_path / "desynced", 100, 160), n=2)
    failed = report.failed_episodes()
    assert failed[0] == ["task_done"], str(report)
    assert failed[1] == ["starts_home", "continuity"], str(report)


def test_validation_passes_the_same_recording_in_step(tmp_path):
    report = validate_episodes(record_out_of_step(tmp_path / "in_step", 240, 240), n=2)
    assert report.ok, str(report)
