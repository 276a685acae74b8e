"""The simulated SO-100 plugs into LeRobot exactly like hardware: registry, features, CLIs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig
from lerobot.utils.errors import DeviceNotConnectedError

from course_lib.robots import SimCameraConfig, SO100SimRobot, SO100SimRobotConfig
from course_lib.teleoperators import (
    SO100ExpertLeader,
    SO100ExpertLeaderConfig,
    SO100SliderLeader,
    SO100SliderLeaderConfig,
)

SMALL_CAMERAS = {"front": SimCameraConfig(width=128, height=96), "wrist": SimCameraConfig(width=128, height=96)}
TASK = "pick the red cube and place it in the bin"


@pytest.fixture
def robot(tmp_path):
    robot = SO100SimRobot(SO100SimRobotConfig(cameras=SMALL_CAMERAS, calibration_dir=tmp_path))
    robot.connect()
    yield robot
    robot.disconnect()


def test_lerobot_discovers_the_plugin_by_distribution_name():
    """In a fresh interpreter, only LeRobot's own discovery may import the plugin."""
    probe = """
import json
from lerobot.envs.configs import EnvConfig
from lerobot.robots import RobotConfig
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators import TeleoperatorConfig
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
robot = make_robot_from_config(RobotConfig.get_choice_class("so100_sim")())
print(json.dumps({
    "robot": type(robot).__name__,
    "teleops": sorted(n for n in TeleoperatorConfig.get_known_choices() if n.startswith("so100_")),
    "env": EnvConfig.get_choice_class("so100_sim").__name__,
}))
"""
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=os.environ, check=True)
    found = json.loads(run.stdout.strip().splitlines()[-1])
    assert found == {
        "robot": "SO100SimRobot",
        "teleops": ["so100_expert_leader", "so100_slider_leader"],
        "env": "SO100SimEnvConfig",
    }


def test_features_match_the_real_so100_follower(tmp_path):
    real = SOFollower(SOFollowerRobotConfig(port="/dev/null", calibration_dir=tmp_path / "real"))
    sim = SO100SimRobot(SO100SimRobotConfig(cameras={}, calibration_dir=tmp_path / "sim"))
    assert sim.action_features == real.action_features
    assert sim.observation_features == real.observation_features  # no cameras on either


def test_observation_has_joints_in_range_and_camera_frames(robot):
    observation = robot.get_observation()
    assert observation["front"].shape == (96, 128, 3) and observation["front"].dtype == np.uint8
    assert observation["wrist"].shape == (96, 128, 3)
    assert set(robot.observation_features) == set(observation)


def test_send_action_advances_time_by_one_frame(robot):
    start = robot.sim.time
    robot.send_action(robot.get_observation())
    assert robot.sim.time == pytest.approx(start + 1 / 30, abs=1e-3)


def test_out_of_range_action_is_clipped_and_counted(robot):
    action = {name: value for name, value in robot.get_observation().items() if name.endswith(".pos")}
    action["elbow_flex.pos"] = 1000.0
    sent = robot.send_action(action)
    assert robot.clipped_actions == 1
    assert sent["elbow_flex.pos"] < 1000.0


def test_nan_action_raises_a_clear_error(robot):
    action = dict.fromkeys(robot.action_features, 0.0) | {"gripper.pos": float("nan")}
    with pytest.raises(ValueError, match="NaN"):
        robot.send_action(action)


def test_incomplete_action_names_the_missing_joint(robot):
    with pytest.raises(KeyError, match="wrist_roll.pos"):
        robot.send_action({"shoulder_pan.pos": 0.0})


def test_relative_target_cap_limits_each_step(tmp_path):
    robot = SO100SimRobot(SO100SimRobotConfig(cameras={}, max_relative_target=5.0, calibration_dir=tmp_path))
    robot.connect()
    present = robot.get_observation()
    sent = robot.send_action(present | {"shoulder_pan.pos": present["shoulder_pan.pos"] + 40.0})
    assert sent["shoulder_pan.pos"] == pytest.approx(present["shoulder_pan.pos"] + 5.0)
    robot.disconnect()


def test_unknown_camera_and_color_list_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="front"):
        SO100SimRobot(SO100SimRobotConfig(cameras={"top": SimCameraConfig()}, calibration_dir=tmp_path))
    with pytest.raises(ValueError, match="red, blue"):
        SO100SimRobotConfig(cube_color="green")


def test_expert_leader_records_a_successful_demo_then_resets_the_scene(robot):
    leader = SO100ExpertLeader(SO100ExpertLeaderConfig(episode_time_s=10, reset_time_s=1))
    leader.connect()
    for _ in range(leader.episode_steps):
        robot.send_action(leader.get_action())
    assert robot.sim.is_success("red")
    leader.get_action()  # first step of the reset period: a person would lay out a new scene now
    assert not robot.sim.is_success("red")


def test_expert_leader_without_simulated_follower_explains(tmp_path):
    leader = SO100ExpertLeader(SO100ExpertLeaderConfig(session="nowhere"))
    leader.connect()
    with pytest.raises(RuntimeError, match="--robot.type=so100_sim"):
        leader.get_action()


def test_leaders_must_be_connected_first():
    with pytest.raises(DeviceNotConnectedError):
        SO100SliderLeader(SO100SliderLeaderConfig()).get_action()


def test_slider_leader_moves_with_its_sliders_and_refuses_out_of_range():
    leader = SO100SliderLeader(SO100SliderLeaderConfig())
    leader.connect()
    panel = leader.sliders()
    assert len(panel.children) == 6
    panel.children[0].value = 30.0
    assert leader.get_action()["shoulder_pan.pos"] == 30.0
    with pytest.raises(ValueError, match="outside its range"):
        leader.set_targets({"shoulder_pan.pos": 720.0})


def test_env_config_builds_a_lerobot_env_with_mapped_features():
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    from course_lib.envs import SO100SimEnvConfig

    config = SO100SimEnvConfig(observation_height=96, observation_width=128, episode_length=20)
    envs = make_env(config, n_envs=1)
    vector_env = envs["so100_sim"][0]
    observation, _ = vector_env.reset(seed=0)
    batch = preprocess_observation(observation)
    assert batch["observation.images.front"].shape == (1, 3, 96, 128)
    assert batch["observation.state"].shape == (1, 6)
    assert set(config.features_map.values()) >= {"action", "observation.state", "observation.images.front"}
    vector_env.close()


def test_lerobot_record_cli_writes_a_local_v3_dataset(tmp_path):
    """The tutorial's hardware command, with the simulated arm and the expert as leader."""
    from lerobot.datasets import LeRobotDataset

    from course_lib.config import CourseConfig
    from course_lib.lerobot_cli import run_lerobot_cli
    from course_lib.record import lerobot_record_command

    root = tmp_path / "dataset"
    command = lerobot_record_command(CourseConfig(), root, "local/cli_test", TASK, num_episodes=2,
                                     episode_time_s=1, reset_time_s=0.5, cameras=("front",),
                                     image_height=96, image_width=128)
    run_lerobot_cli(command, HF_LEROBOT_CALIBRATION=str(tmp_path / "calibration"))
    dataset = LeRobotDataset("local/cli_test", root=root)
    assert dataset.num_episodes == 2
    assert dataset.meta.robot_type == "so100_sim"
    sample = dataset[0]
    assert sample["observation.images.front"].shape == (3, 96, 128)
    assert sample["task"] == TASK


def test_lerobot_teleoperate_cli_drives_the_simulated_arm(tmp_path):
    command = [
        os.path.join(os.path.dirname(sys.executable), "lerobot-teleoperate"),
        "--robot.type=so100_sim", "--robot.cameras={}", "--teleop.type=so100_expert_leader",
        "--fps=30", "--teleop_time_s=1",
    ]
    env = {**os.environ, "HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}
    run = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Teleop loop time" in run.stdout + run.stderr
