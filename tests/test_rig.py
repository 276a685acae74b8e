"""The virtual rig's parts: arms, expert leader, protocol, control socket, camera, command line.

End-to-end runs with LeRobot's own drivers are in ``test_rig_lerobot.py``.
"""

import io
import logging
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from lerobot.motors import Motor, MotorNormMode
from lerobot.motors.feetech import FeetechMotorsBus

from course_lib.sim.feetech import PtyPort, SimBus, SimServo
from course_lib.sim.rig import RigClient, RigError, RigNotRunning, start_rig
from course_lib.sim.rig.arms import FollowerArm, LeaderArm, mount_offsets, to_lerobot
from course_lib.sim.rig.expert_leader import ExpertLeader, RigScene
from course_lib.sim.rig.lerobot_ports import is_rig_port
from course_lib.sim.rig.protocol import read_message, write_message
from course_lib.sim.rig.settings import StateFolder, load_factor, load_settings
from course_lib.sim.scene import HOME_POSE, SO100Sim
from course_lib.sim.units import JOINT_LIMITS, MOTOR_NAMES

PHYSICS_STEPS_PER_S = 480


@pytest.fixture
def follower() -> FollowerArm:
    sim = SO100Sim()
    yield FollowerArm(sim, threading.Lock(), hand_speed_deg_s=90.0)
    sim.close()


def run_for(arm: FollowerArm, seconds: float) -> None:
    arm.advance(round(seconds * PHYSICS_STEPS_PER_S))


# ----- arms ---------------------------------------------------------------------------------------
def test_mount_offsets_are_fixed_by_the_seed_and_differ_between_motors_and_arms():
    follower = mount_offsets(7, "follower")
    assert follower == mount_offsets(7, "follower")
    assert follower != mount_offsets(7, "leader") and follower != mount_offsets(8, "follower")
    assert len(set(follower)) == len(MOTOR_NAMES) and all(0 <= tick < 4096 for tick in follower)


def test_a_hand_holds_a_limp_follower_joint_exactly_at_its_limits_against_gravity(follower):
    lows = {motor: low for motor, (low, _) in JOINT_LIMITS.items()}
    follower.move_by_hand(lows)
    run_for(follower, 2.5)  # 160 degrees of wrist roll at 90 deg/s
    assert follower.truth() == pytest.approx(lows, abs=1e-9)
    run_for(follower, 0.5)
    assert follower.truth() == pytest.approx(lows, abs=1e-9)


def test_the_hand_moves_at_its_speed(follower):
    start = follower.truth()["elbow_flex"]
    follower.move_by_hand({"elbow_flex": start + 60.0})
    run_for(follower, 0.25)
    assert follower.truth()["elbow_flex"] == pytest.approx(start + 90.0 * 0.25, abs=0.2)


def test_torque_on_the_motor_tracks_its_goal_and_the_hand_is_refused(follower):
    follower.shafts[MOTOR_NAMES.index("shoulder_pan")].drive(30.0)
    run_for(follower, 1.0)
    assert follower.truth()["shoulder_pan"] == pytest.approx(30.0, abs=1.0)
    with pytest.raises(ValueError, match="torque is on"):
        follower.move_by_hand({"shoulder_pan": 0.0})
    follower.shafts[MOTOR_NAMES.index("shoulder_pan")].drive(None)  # torque off: the hand holds it there
    held = follower.truth()["shoulder_pan"]
    run_for(follower, 0.5)
    assert follower.truth()["shoulder_pan"] == pytest.approx(held, abs=1e-9)


def test_hand_targets_outside_a_joint_range_or_unknown_motors_are_refused(follower):
    with pytest.raises(ValueError, match=r"outside its range \[0.0, 100.0\]"):
        follower.move_by_hand({"gripper": 101.0})
    with pytest.raises(ValueError, match="unknown motor 'elbow'"):
        follower.move_by_hand({"elbow": 0.0})


def test_the_gripper_shaft_turns_through_the_jaw_angle():
    leader = LeaderArm(threading.Lock(), hand_speed_deg_s=1000.0)
    leader.move_by_hand({"gripper": 100.0})
    leader.advance(1.0)
    assert leader.shafts[MOTOR_NAMES.index("gripper")].angle_deg() == pytest.approx(90.0)
    assert to_lerobot(leader.angles_deg())[-1] == pytest.approx(100.0)


def test_a_leader_motor_with_torque_on_moves_to_its_goal_and_the_expert_leaves_it_there():
    leader = LeaderArm(threading.Lock(), hand_speed_deg_s=100.0)
    leader.shafts[0].drive(20.0)
    leader.advance(0.1)
    assert leader.truth()["shoulder_pan"] == pytest.approx(10.0)
    leader.place(np.zeros(len(MOTOR_NAMES)))
    assert leader.truth()["shoulder_pan"] == pytest.approx(10.0)
    assert leader.truth()["elbow_flex"] == 0.0


# ----- expert leader ------------------------------------------------------------------------------
@pytest.fixture
def expert(follower):
    scene = RigScene(follower, seed=3, cube_color="red")
    scene.new_scene()
    leader = LeaderArm(follower.lock, hand_speed_deg_s=90.0)
    expert = ExpertLeader(scene, leader, pause_s=0.5)
    expert.set_active(True)
    return expert


def live_for(expert: ExpertLeader, seconds: float, tick_s: float = 1 / 30) -> None:
    """The rig's loop, fast-forwarded: physics, then the expert's tick."""
    for _ in range(round(seconds / tick_s)):
        run_for(expert.scene.follower, tick_s)
        expert.tick(expert.scene.follower.lock)


def test_without_cues_the_expert_demonstrates_pauses_and_lays_out_a_new_scene(expert):
    live_for(expert, 1.0)
    assert not np.allclose(to_lerobot(expert.leader.angles_deg()), HOME_POSE, atol=1.0)  # demonstrating
    assert expert.scene.scenes == 1
    live_for(expert, 7.0)  # the demo (6.6 s) and the pause
    assert expert.scene.scenes == 2


def test_cues_pace_the_expert_like_lerobot_record(expert):
    live_for(expert, 1.0)
    expert.cue("reset")
    live_for(expert, 0.1)
    assert expert.scene.scenes == 2
    assert to_lerobot(expert.leader.angles_deg()) == pytest.approx(HOME_POSE)
    live_for(expert, 8.0)  # no episode cue: the expert waits at home
    assert expert.scene.scenes == 2 and to_lerobot(expert.leader.angles_deg()) == pytest.approx(HOME_POSE)
    expert.cue("episode")
    live_for(expert, 1.0)
    assert not np.allclose(to_lerobot(expert.leader.angles_deg()), HOME_POSE, atol=1.0)
    expert.cue("episode")  # a second episode in the same scene starts with a new one
    live_for(expert, 0.1)
    assert expert.scene.scenes == 3
    expert.cue("reset")
    expert.cue("episode")  # both before the next tick: neither is lost
    live_for(expert, 0.5)
    assert expert.scene.scenes == 4
    assert not np.allclose(to_lerobot(expert.leader.angles_deg()), HOME_POSE, atol=1.0)
    with pytest.raises(ValueError, match="unknown cue"):
        expert.cue("pause")


def test_cues_are_ignored_while_the_hand_moves_the_leader(expert):
    expert.set_active(False)
    expert.cue("reset")
    live_for(expert, 0.2)
    assert expert.scene.scenes == 1


def test_a_hand_at_the_follower_keeps_the_self_running_expert_from_laying_out_a_new_scene(expert):
    """lerobot-calibrate of the follower under `--leader expert`: a new scene would take the arm from the hand."""
    follower = expert.scene.follower
    live_for(expert, 1.0)
    follower.move_by_hand({"elbow_flex": 0.0, "wrist_flex": 80.0})
    live_for(expert, 8.0)  # the demo (6.6 s) and the pause are over: a new scene was due
    assert expert.scene.scenes == 1
    assert follower.truth() == pytest.approx(follower.truth() | {"elbow_flex": 0.0, "wrist_flex": 80.0})
    follower.shafts[0].drive(0.0)  # a teleoperation connects: the follower's motors drive it
    live_for(expert, 0.1)
    assert expert.scene.scenes == 2


# ----- LeRobot's driver on a rig's port -----------------------------------------------------------
CALIBRATED = {"Min_Position_Limit": 795, "Max_Position_Limit": 3299}


class EchoingBus(SimBus):
    """Servos that answer the next packet twice when told: one reply is left over in the host's input,
    as when a reply came after the host had given up and asked again."""

    answer_twice = False

    def replies(self, data: bytes, baudrate: int | None = None) -> list[bytes]:
        replies = super().replies(data, baudrate)
        if self.answer_twice and replies:
            self.answer_twice, replies[-1] = False, replies[-1] * 2
        return replies


@pytest.fixture
def rig_port(tmp_path):
    """An arm's port as a rig serves it (a link in a state folder that holds rig.pid), with the leader's servos."""
    state = StateFolder(tmp_path)
    state.lock.write_text("1\n")
    servos = [SimServo(i + 1, shaft, 2047, dict(CALIBRATED))
              for i, shaft in enumerate(LeaderArm(threading.Lock(), 90.0).shafts)]
    port = PtyPort(EchoingBus(servos), link=state.port_link("leader")).start()
    yield port
    port.stop()


def plain_lerobot_bus(port: PtyPort) -> FeetechMotorsBus:
    """LeRobot's bus as lerobot-teleoperate builds it, on the port's stable link."""
    motors = {motor: Motor(i + 1, "sts3215", MotorNormMode.DEGREES) for i, motor in enumerate(MOTOR_NAMES)}
    bus = FeetechMotorsBus(str(port.link), motors)
    bus.connect(handshake=False)
    return bus


def test_a_rigs_ports_are_told_from_other_ports(rig_port, tmp_path):
    assert is_rig_port(str(rig_port.link)) and not is_rig_port("/dev/ttyACM0")
    (tmp_path / "elsewhere").symlink_to(rig_port.path)
    assert not is_rig_port(str(tmp_path / "elsewhere"))  # not in a state folder, nor the workspace rig's


def test_a_lerobot_bus_on_a_rig_port_drops_a_reply_left_in_its_input(rig_port):
    bus = plain_lerobot_bus(rig_port)
    rig_port.bus.answer_twice = True
    assert bus.read("Min_Position_Limit", "elbow_flex", normalize=False, num_retry=3) == 795
    assert bus.read("Max_Position_Limit", "elbow_flex", normalize=False, num_retry=3) == 3299  # not 795 again
    bus.disconnect(disable_torque=False)


def test_a_lerobot_bus_on_a_rig_that_stopped_says_so_down_to_its_last_error(rig_port):
    """lerobot-teleoperate's loop fails, then its clean-up disconnects: both name the rig, not termios."""
    bus = plain_lerobot_bus(rig_port)
    rig_port.stop()  # as a killed rig: its pseudo-terminal hangs up
    with pytest.raises(RigNotRunning, match="has stopped"):
        bus.sync_read("Present_Position", num_retry=2)
    with pytest.raises(RigNotRunning, match="start it with: python -m course_lib.sim.rig"):
        bus.disconnect()


# ----- protocol -----------------------------------------------------------------------------------
def test_messages_and_their_payload_round_trip():
    stream = io.BytesIO()
    write_message(stream, {"shape": [1, 2, 3]}, b"abcdef")
    write_message(stream, {"cmd": "status"})
    stream.seek(0)
    assert read_message(stream) == ({"shape": [1, 2, 3], "nbytes": 6}, b"abcdef")
    assert read_message(stream) == ({"cmd": "status"}, b"")
    assert read_message(stream) is None


def test_settings_name_a_missing_or_unknown_key(tmp_path):
    path = tmp_path / "rig.json"
    path.write_text('{"fps": 30, "colour": "red"}')
    with pytest.raises(ValueError, match=r"unknown keys \['colour'\].*'cube_color'"):
        load_settings(path)


# ----- the rig process ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with start_rig(tmp_path_factory.mktemp("rig") / "state") as process:
        yield process


def test_the_rig_exposes_its_ports_as_stable_links_to_pseudo_terminals(rig):
    status = rig.client.status()
    assert status["pid"] == rig.process.pid
    for arm, port in (("follower", rig.follower_port), ("leader", rig.leader_port)):
        assert StateFolder(rig.state.path).port_link(arm).resolve() == Path(status["ports"][arm])
        assert port == status["links"][arm]


def test_the_rig_prints_what_to_paste(rig):
    output = rig.log_tail()
    ports = f"COURSE_ROBOT_PORT={rig.follower_port} COURSE_LEADER_PORT={rig.leader_port}"
    assert f"export COURSE_HARDWARE=1 {ports} COURSE_CAMERA_TYPE=so100_rig" in output
    assert f"lerobot-calibrate --robot.type=so100_follower --robot.port={rig.follower_port}" in output


def test_frames_come_in_the_size_asked_for(rig):
    frame = rig.client.frame("front", width=128, height=96)
    assert frame.shape == (96, 128, 3) and frame.dtype == np.uint8 and frame.flags.writeable
    assert rig.client.frame("wrist", width=64, height=48).shape == (48, 64, 3)
    with pytest.raises(RigError, match="unknown camera 'side'; the rig's cameras: front, wrist"):
        rig.client.frame("side")


def test_the_hand_moves_the_follower_and_truth_reports_it(rig):
    truth = rig.client.move_by_hand("follower", {"wrist_flex": 40.0, "gripper": 60.0}, speed_deg_s=400.0)
    assert truth["wrist_flex"] == pytest.approx(40.0) and truth["gripper"] == pytest.approx(60.0)


def test_bad_requests_get_an_error_and_the_rig_keeps_running(rig):
    with socket.socket(socket.AF_UNIX) as raw:
        raw.connect(str(rig.state.socket))
        stream = raw.makefile("rwb")
        stream.write(b"this is not json\n[1, 2]\n")
        stream.flush()
        assert "bad request" in read_message(stream)[0]["error"]
        assert "must be a JSON object" in read_message(stream)[0]["error"]
    errors = [
        (lambda: rig.client.request("fly"), "unknown command 'fly'"),
        (lambda: rig.client.truth("third_arm"), "unknown arm 'third_arm'"),
        (lambda: rig.client.request("truth"), "missing 1 required positional argument: 'arm'"),
        (lambda: rig.client.unplug("follower", "elbow"), "unknown motor 'elbow'"),
        (lambda: rig.client.leader("robot"), "unknown leader mode 'robot'"),
        (lambda: rig.client.scene(cube_color="ultraviolet"), "unknown cube color 'ultraviolet'"),
        (lambda: rig.client.hand("follower", {"elbow_flex": 10.0}, speed_deg_s=-1), "must be positive"),
    ]
    for call, message in errors:
        with pytest.raises(RigError, match=message):
            call()
    assert rig.client.status()["pid"] == rig.process.pid


def test_the_leader_driven_by_the_expert_refuses_the_hand(rig):
    rig.client.leader("expert")
    try:
        with pytest.raises(RigError, match="the expert moves the leader"):
            rig.client.hand("leader", {"elbow_flex": 0.0})
        assert rig.client.status()["leader"] == "expert"
    finally:
        rig.client.leader("hand")


def test_a_new_scene_restarts_the_seed_sequence_and_the_camera_films_it(rig):
    assert rig.client.scene(seed=42, cube_color="blue") == {"seed": 42, "scenes": 1, "cube_color": "blue"}
    assert rig.client.truth("follower") == pytest.approx(dict(zip(MOTOR_NAMES, HOME_POSE)))
    same_scene = SO100Sim()
    same_scene.reset(seed=42, cube_color="blue")
    expected = same_scene.render("front", 96, 128).astype(int)
    same_scene.close()
    differing = np.abs(rig.client.frame("front", 128, 96) - expected).max(axis=2) > 40
    assert differing.mean() < 0.002  # another seed's cubes differ in about 1 % of the pixels


def test_a_second_rig_on_the_same_state_folder_names_the_first(rig):
    with pytest.raises(RuntimeError, match=f"a rig \\(pid {rig.process.pid}\\) already runs on"):
        start_rig(rig.state.path)


def test_the_camera_reads_frames_and_forwards_record_cues(rig, monkeypatch, caplog):
    from lerobot.cameras.utils import make_cameras_from_configs

    from course_lib.sim.rig import camera

    caplog.set_level(logging.INFO)  # lerobot-record logs its announcements at INFO
    cues = []
    monkeypatch.setattr(camera, "_forwarder", None)
    monkeypatch.setattr(RigClient, "cue", lambda self, kind: cues.append(kind))
    config = camera.RigCameraConfig(width=128, height=96, rig=str(rig.state.path))
    front = make_cameras_from_configs({"front": config})["front"]  # found the way LeRobot finds it
    front.connect()
    try:
        assert front.read_latest().shape == (96, 128, 3)
        for message in ("Recording episode 0", "Reset the environment", "Stop recording"):
            logging.getLogger().info(message)
        assert cues == ["episode", "reset"]
    finally:
        front.disconnect()
        logging.getLogger().removeHandler(camera._forwarder)


def test_a_camera_without_a_rig_says_how_to_start_one(tmp_path):
    from course_lib.sim.rig.camera import RigCamera, RigCameraConfig

    with pytest.raises(RigNotRunning, match="start it with: python -m course_lib.sim.rig"):
        RigCamera(RigCameraConfig(rig=str(tmp_path))).connect()
    with pytest.raises(ValueError, match="unknown rig camera 'top'"):
        RigCameraConfig(name="top")


def test_help_lists_the_options():
    result = subprocess.run([sys.executable, "-m", "course_lib.sim.rig", "--help"], capture_output=True, text=True,
                            timeout=60 * load_factor())
    assert result.returncode == 0 and "--state-dir" in result.stdout and "--leader" in result.stdout


def test_the_control_socket_is_its_users_alone_whatever_the_umask(tmp_path):
    import os
    import stat

    from course_lib.sim.rig.control import ControlServer

    previous = os.umask(0)  # the most permissive a learner's shell could have
    try:
        server = ControlServer(tmp_path / "rig.sock", rig=None)
    finally:
        os.umask(previous)
    try:
        assert stat.S_IMODE(os.stat(tmp_path / "rig.sock").st_mode) == 0o600
    finally:
        server.server_close()
