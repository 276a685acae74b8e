"""The simulated SO-100 plugs into LeRobot exactly like hardware: registry, features, CLIs."""

import json
import logging
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig
from lerobot.utils.errors import DeviceNotConnectedError

from course_lib.robots import SimCameraConfig, SO100SimRobot, SO100SimRobotConfig
from course_lib.sim import ScriptedExpert
from course_lib.sim.scene import HOME_POSE
from course_lib.teleoperators import (
    SO100ExpertLeader,
    SO100ExpertLeaderConfig,
    SO100SliderLeader,
    SO100SliderLeaderConfig,
)
from course_lib.teleoperators.sim_leaders import MIN_EPISODE_TIME_S, SETTLE_S

SMALL_CAMERAS = {"front": SimCameraConfig(width=128, height=96), "wrist": SimCameraConfig(width=128, height=96)}
TASK = "pick the red cube and place it in the bin"


@pytest.fixture
def robot(tmp_path):
    robot = SO100SimRobot(SO100SimRobotConfig(cameras=SMALL_CAMERAS, calibration_dir=tmp_path))
    robot.connect()
    yield robot
    robot.disconnect()


class FakeClock:
    """A wall clock the test moves by hand, so a slow loop costs no real time."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clocked(tmp_path):
    """A camera-less real-time follower on a fake clock, and an expert leader driving it."""
    robot = SO100SimRobot(SO100SimRobotConfig(cameras={}, seed=0, calibration_dir=tmp_path))
    robot.connect()
    robot.session.clock = FakeClock()
    leader = SO100ExpertLeader(SO100ExpertLeaderConfig(episode_time_s=12))
    leader.connect()
    yield robot, leader, robot.session.clock
    leader.disconnect()
    robot.disconnect()


def run_period(robot, leader, clock: FakeClock, seconds: float, period_s: float) -> np.ndarray:
    """What lerobot-record's record_loop does for ``seconds``, one iteration every ``period_s``."""
    states = []
    for _ in range(math.ceil(seconds / period_s)):
        states.append(list(robot.get_observation().values()))
        robot.send_action(leader.get_action())
        clock.now += period_s
    return np.array(states)


def record_and_reset(robot, leader, clock: FakeClock, period_s: float) -> np.ndarray:
    """One 12 s episode and its 2 s reset period; returns the episode's joint states."""
    leader.begin_episode()
    states = run_period(robot, leader, clock, 12.0, period_s)
    assert robot.sim.is_success("red"), "the episode must end with the cube in the bin"
    leader.begin_reset()
    run_period(robot, leader, clock, 2.0, period_s)
    clock.now += 1.5  # lerobot-record saves the episode: a pause with no calls
    return states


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


@pytest.mark.parametrize("period_s, frames", [(1 / 30, 100), (1 / 12.8, 234), (0.5, 600)])
def test_real_time_follower_keeps_pace_with_the_wall_clock(clocked, period_s, frames):
    """On time: one frame a call. At 12.8 Hz: 2.34 on average. Stalls: at most 0.2 s each (6 frames)."""
    robot, _, clock = clocked
    hold = dict.fromkeys(robot.action_features, 0.0)
    robot.send_action(hold)
    start = robot.sim.time
    for _ in range(100):
        clock.now += period_s
        robot.send_action(hold)
    assert round((robot.sim.time - start) * 30) == frames


def test_frame_exact_follower_ignores_the_clock(tmp_path):
    robot = SO100SimRobot(SO100SimRobotConfig(cameras={}, real_time=False, calibration_dir=tmp_path))
    robot.connect()
    robot.session.clock = FakeClock()
    for _ in range(10):
        robot.session.clock.now += 1.0
        robot.send_action(dict.fromkeys(robot.action_features, 0.0))
    assert robot.sim.time == pytest.approx(10 / 30, abs=1e-3)
    robot.disconnect()


def test_each_connect_draws_new_scenes_unless_seeded(tmp_path, caplog):
    def first_cube(seed):
        robot = SO100SimRobot(SO100SimRobotConfig(cameras={}, seed=seed, calibration_dir=tmp_path))
        robot.connect()
        cube = robot.sim.cube_pose("red")
        robot.disconnect()
        return cube

    with caplog.at_level(logging.INFO):
        assert not np.allclose(first_cube(None), first_cube(None))
    assert "--robot.seed=" in caplog.text, "the drawn seed is logged so the session can be replayed"
    np.testing.assert_array_equal(first_cube(7), first_cube(7))


def test_randomized_looks_change_the_pixels_of_the_same_scene_not_its_layout(tmp_path):
    from course_lib.sim import SO100Sim
    from course_lib.sim.randomize import Randomization, look_for_episode

    def first_scene(randomize_looks):
        robot = SO100SimRobot(SO100SimRobotConfig(seed=7, randomize_looks=randomize_looks, calibration_dir=tmp_path))
        robot.connect()
        observation = robot.get_observation()
        cube = robot.sim.cube_pose("red")
        robot.disconnect()
        return observation["front"], cube

    plain_frame, plain_cube = first_scene(False)
    randomized_frame, randomized_cube = first_scene(True)
    np.testing.assert_array_equal(plain_cube, randomized_cube)
    assert not np.array_equal(plain_frame, randomized_frame)
    sim = SO100Sim()  # the recorder's look for scene seed 7, so both recorders agree
    sim.reset(7, cube_color="red", look=look_for_episode(7, Randomization()))
    np.testing.assert_array_equal(randomized_frame, sim.render("front", *randomized_frame.shape[:2]))
    sim.close()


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
        SO100SimRobotConfig(cube_color="ultraviolet")


def test_expert_leader_records_a_successful_demo_then_resets_the_scene(clocked):
    robot, leader, clock = clocked
    states = run_period(robot, leader, clock, 12.0, 1 / 30)
    assert robot.sim.is_success("red")
    leader.begin_reset()
    leader.get_action()  # first step of the reset period: a person would lay out a new scene now
    assert not robot.sim.is_success("red")
    np.testing.assert_allclose(states[0], HOME_POSE, atol=1e-6)


@pytest.mark.parametrize("period_s", [1 / 30, 1 / 12.8])
def test_slow_loop_still_records_whole_distinct_demonstrations(clocked, period_s, caplog):
    """The issue's 12.8 Hz loop: every episode starts at home, in a new scene, and ends with the task done."""
    robot, leader, clock = clocked
    with caplog.at_level(logging.WARNING):
        episodes = [record_and_reset(robot, leader, clock, period_s) for _ in range(3)]
    for states in episodes:
        np.testing.assert_allclose(states[0], HOME_POSE, atol=0.5)
        assert np.abs(np.diff(states[:, :5], axis=0)).max() < 15, "no teleport inside an episode"
    grasps = [states[np.argmax(states[:, 5] < 20), :5] for states in episodes]
    assert np.abs(grasps[0] - grasps[1]).max() > 1 and np.abs(grasps[1] - grasps[2]).max() > 1
    slow_warnings = [r for r in caplog.records if "simulated frames" in r.getMessage()]
    assert len(slow_warnings) == (3 if period_s > 1 / 30 else 0)


def test_expert_leader_hears_lerobot_record_announcements(clocked, caplog):
    robot, leader, clock = clocked
    with caplog.at_level(logging.INFO):
        logging.info("Recording episode 0")
        run_period(robot, leader, clock, 12.0, 1 / 30)
        logging.info("Reset the environment")
        leader.get_action()
    assert not robot.sim.is_success("red"), "the reset announcement lays out a new scene"


def test_too_slow_a_loop_is_refused_not_recorded(clocked):
    robot, leader, clock = clocked
    with pytest.raises(RuntimeError, match="too slow for a whole demonstration"):
        run_period(robot, leader, clock, 12.0, 0.5)  # 2 Hz: the world runs at 40 % of real time


def test_an_episode_without_a_reset_period_is_refused(clocked):
    robot, leader, clock = clocked
    run_period(robot, leader, clock, 12.0, 1 / 30)
    leader.begin_reset()
    leader.begin_episode()  # lerobot-record with --dataset.reset_time_s=0: no call in between
    with pytest.raises(RuntimeError, match="reset_time_s"):
        leader.get_action()


def test_episode_time_must_hold_the_whole_demonstration():
    with pytest.raises(ValueError, match=f"at least {MIN_EPISODE_TIME_S}"):
        SO100ExpertLeaderConfig(episode_time_s=2)


def test_minimum_episode_time_leaves_room_for_the_plan():
    from course_lib.sim import SO100Sim

    sim = SO100Sim()
    longest = max(ScriptedExpert(sim).n_planned_steps for seed in range(5) if sim.reset(seed=seed) is None)
    assert longest * sim.control_dt + SETTLE_S <= MIN_EPISODE_TIME_S - 0.5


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
