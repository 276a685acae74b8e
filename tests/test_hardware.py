"""The hardware switch: which flags change on a real arm, and the arm check's errors."""

import json

import pytest

from course_lib import hardware
from course_lib.config import CourseConfig

REAL = CourseConfig(hardware=True, robot_port="/dev/ttyACM1", leader_port="/dev/ttyACM0")


def test_usb_cameras_by_index_or_the_rigs_cameras_by_name():
    usb = hardware.camera_specs(REAL, ("front", "wrist"), 480, 640)
    assert "front: {type: opencv, index_or_path: 0" in usb and "wrist: {type: opencv, index_or_path: 1" in usb
    rig = CourseConfig(hardware=True, robot_port="/dev/pts/3", camera_type="so100_rig")
    assert "front: {type: so100_rig, name: front, width: 128, height: 96" in hardware.camera_specs(rig, ("front",), 96, 128)


def test_an_unknown_camera_type_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="opencv or so100_rig"):
        CourseConfig(camera_type="webcam")


def test_rollout_command_runs_the_saved_policy_on_the_follower(tmp_path):
    model = tmp_path / "best" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "config.json").write_text(json.dumps({"type": "act"}))
    command = hardware.lerobot_rollout_command(REAL, tmp_path / "best", "pick the red cube", 20, ("front",), 96, 128)
    assert command[0] == "lerobot-rollout" and f"--policy.path={model}" in command
    assert "--robot.type=so100_follower" in command and "--duration=20" in command
    assert not any(flag.startswith("--teleop") for flag in command)


def test_rollout_command_refuses_a_folder_without_a_policy(tmp_path):
    with pytest.raises(FileNotFoundError, match="no trained policy"):
        hardware.lerobot_rollout_command(REAL, tmp_path, "pick", 20, ("front",), 96, 128)


def test_check_arm_reports_a_wrong_port_with_the_fix():
    ok, detail = hardware.check_arm("/dev/does-not-exist", "follower")
    assert not ok and "lerobot-find-port" in detail
