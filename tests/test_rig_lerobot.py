"""LeRobot's own SO-100 drivers (``SOFollower``, ``SOLeader``) against the virtual rig, end to end.

The calibration is done as ``lerobot-calibrate`` does it, with the hand moves a person makes
played by the rig's client: torque off, joints to the middle, ``set_half_turn_homings``, every
joint through its range while positions are recorded, calibration written. After that, LeRobot
must read the simulator's true joint values, through the real Feetech protocol on a pty.
Run with ``-s`` to see the measurements.
"""

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
from lerobot.motors import MotorCalibration
from lerobot.motors.feetech import OperatingMode
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig
from lerobot.teleoperators.so_leader import SOLeader, SOLeaderTeleopConfig

from course_lib.calibration.measure import still_reading
from course_lib.sim.rig import RigClient, RigNotRunning, RigProcess, start_rig
from course_lib.sim.rig.camera import RigCameraConfig
from course_lib.sim.rig.settings import load_factor
from course_lib.sim.scene import SO100Sim
from course_lib.sim.units import JOINT_LIMITS, LOWER_LIMITS, MOTOR_NAMES, UPPER_LIMITS, lerobot_to_sim

HAND_SPEED_DEG_S = 720.0  # a quick hand: the sweeps take a second
MIDDLE = {motor: 50.0 if motor == "gripper" else 0.0 for motor in MOTOR_NAMES}
FULL_TURN_MOTOR = "wrist_roll"  # LeRobot gives it the whole turn instead of recording its range
BODY_TOLERANCE_DEG = 0.5
GRIPPER_TOLERANCE = 1.0  # of 0-100
STILL_TIMEOUT_S = 3.0  # on an idle machine, as every wait here: stretched by the load


def wait_for_sim_time(client: RigClient, seconds: float) -> None:
    """Let ``seconds`` of the rig's simulated time pass: on a busy machine it runs slower than the clock."""
    until = client.status()["sim_time_s"] + seconds
    deadline = time.monotonic() + 10 * seconds * load_factor()  # only for a rig that has stalled for good
    while client.status()["sim_time_s"] < until:
        assert time.monotonic() < deadline, f"the rig's simulation stalled: {client.status()}"
        time.sleep(0.02)


def calibrate_by_hand(device: SOFollower | SOLeader, client: RigClient, arm: str) -> None:
    """``SOFollower.calibrate`` without its prompts: the rig's hand makes the moves a person would."""
    bus = device.bus
    bus.connect()
    bus.disable_torque()
    for motor in bus.motors:
        bus.write("Operating_Mode", motor, OperatingMode.POSITION.value)
    client.move_by_hand(arm, MIDDLE, speed_deg_s=HAND_SPEED_DEG_S)
    homings = bus.set_half_turn_homings()
    swept = [motor for motor in MOTOR_NAMES if motor != FULL_TURN_MOTOR]
    mins = bus.sync_read("Present_Position", swept, normalize=False)
    maxes = dict(mins)
    for end in (0, 1):  # record_ranges_of_motion's loop, while the hand sweeps every joint to one end
        targets = {motor: JOINT_LIMITS[motor][end] for motor in swept}
        client.hand(arm, targets, speed_deg_s=HAND_SPEED_DEG_S)
        arrived = False
        while True:
            positions = bus.sync_read("Present_Position", swept, normalize=False)
            mins = {motor: min(mins[motor], positions[motor]) for motor in swept}
            maxes = {motor: max(maxes[motor], positions[motor]) for motor in swept}
            if arrived:
                break
            truth = client.truth(arm)
            arrived = all(truth[motor] == pytest.approx(value, abs=1e-6) for motor, value in targets.items())
    client.move_by_hand(arm, MIDDLE, speed_deg_s=HAND_SPEED_DEG_S)
    mins[FULL_TURN_MOTOR], maxes[FULL_TURN_MOTOR] = 0, 4095
    device.calibration = {
        motor: MotorCalibration(id=m.id, drive_mode=0, homing_offset=homings[motor],
                                range_min=mins[motor], range_max=maxes[motor])
        for motor, m in bus.motors.items()
    }
    bus.write_calibration(device.calibration)
    device._save_calibration()
    bus.disconnect(disable_torque=True)


def follower_config(rig: RigProcess, calibration_dir: Path) -> SOFollowerRobotConfig:
    camera = RigCameraConfig(width=128, height=96, rig=str(rig.state.path), follow_record_cues=False)
    return SOFollowerRobotConfig(port=rig.follower_port, id="follower", calibration_dir=calibration_dir,
                                 cameras={"front": camera})


def leader_config(rig: RigProcess, calibration_dir: Path) -> SOLeaderTeleopConfig:
    return SOLeaderTeleopConfig(port=rig.leader_port, id="leader", calibration_dir=calibration_dir)


def free_poses(count: int, seed: int = 0) -> list[np.ndarray]:
    """Random poses across the joint ranges in which the arm touches nothing: one that presses on the
    table (or a cube) jitters and never settles for a clean comparison."""
    sim = SO100Sim()
    model, data = sim.model, sim.data
    arm = model.body("base").id
    arm_qpos = [model.joint(motor).qposadr[0] for motor in MOTOR_NAMES]
    rng = np.random.default_rng(seed)
    poses = []
    while len(poses) < count:
        pose = rng.uniform(LOWER_LIMITS, UPPER_LIMITS)
        data.qpos[arm_qpos] = lerobot_to_sim(pose)
        mujoco.mj_forward(model, data)
        contacts = data.contact[: data.ncon]
        if all(arm not in model.body_rootid[model.geom_bodyid[[c.geom1, c.geom2]]] for c in contacts):
            poses.append(pose)
    sim.close()
    return poses


def worst_errors(observed: dict[str, float], truth: dict[str, float]) -> tuple[float, float]:
    """Largest body-joint error (degrees) and gripper error (0-100) of LeRobot's reading."""
    errors = {motor: abs(observed[f"{motor}.pos"] - truth[motor]) for motor in MOTOR_NAMES}
    return max(errors[m] for m in MOTOR_NAMES if m != "gripper"), errors["gripper"]


@pytest.fixture(scope="module")
def state(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rig") / "state"


@pytest.fixture(scope="module")
def rig(state):
    with start_rig(state) as process:
        yield process


@pytest.fixture(scope="module")
def calibration_dir(rig, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("calibration")
    calibrate_by_hand(SOFollower(follower_config(rig, folder)), rig.client, "follower")
    calibrate_by_hand(SOLeader(leader_config(rig, folder)), rig.client, "leader")
    return folder


def test_calibration_by_hand_measures_each_joint_range(rig, calibration_dir):
    calibration = SOFollower(follower_config(rig, calibration_dir)).calibration  # read from its file
    for motor in MOTOR_NAMES:
        low, high = JOINT_LIMITS[motor] if motor != "gripper" else (0.0, 90.0)  # the jaw opens 90 degrees
        expected_ticks = 4095 if motor == FULL_TURN_MOTOR else (high - low) * 4096 / 360
        ticks = calibration[motor].range_max - calibration[motor].range_min
        assert ticks == pytest.approx(expected_ticks, abs=1.5)


def test_a_calibrated_follower_observes_the_true_joints_and_films_the_scene(rig, calibration_dir):
    robot = SOFollower(follower_config(rig, calibration_dir))
    robot.connect()  # calibrated already: no prompt
    try:
        poses = free_poses(5)
        worst_body = worst_gripper = 0.0
        for pose in poses:
            robot.send_action({f"{motor}.pos": float(v) for motor, v in zip(MOTOR_NAMES, pose)})
            # Read between two equal looks at the truth: a rig starved of CPU looks still while its arm
            # is still on the way, so a truth taken *before* the reading may be of another place.
            reading, truth = still_reading(robot, rig.client, STILL_TIMEOUT_S * load_factor())
            body, gripper = worst_errors({f"{m}.pos": v for m, v in reading.items()}, truth)
            worst_body, worst_gripper = max(worst_body, body), max(worst_gripper, gripper)
        print(f"\nLeRobot's reading vs the simulator's truth over {len(poses)} poses: "
              f"body joints {worst_body:.3f} deg, gripper {worst_gripper:.3f} (0-100)")
        assert worst_body < BODY_TOLERANCE_DEG and worst_gripper < GRIPPER_TOLERANCE
        assert robot.get_observation()["front"].shape == (96, 128, 3)
    finally:
        robot.disconnect()


def test_the_leader_reports_the_expert_demonstration(rig, calibration_dir):
    leader = SOLeader(leader_config(rig, calibration_dir))
    leader.connect()
    rig.client.leader("expert")
    try:
        wait_for_sim_time(rig.client, 1.0)  # well into the demonstration's first move
        for _ in range(20):  # the expert places the leader 30 times a second: catch a still moment
            before = rig.client.truth("leader")
            action = leader.get_action()
            if rig.client.truth("leader") == before:
                break
        body, gripper = worst_errors(action, before)
        assert body < BODY_TOLERANCE_DEG and gripper < GRIPPER_TOLERANCE
        assert before["shoulder_lift"] != pytest.approx(MIDDLE["shoulder_lift"], abs=1.0)  # the expert moved it
    finally:
        rig.client.leader("hand")
        leader.disconnect()


def test_teleoperating_the_follower_from_the_expert_led_leader_solves_the_task(rig, calibration_dir):
    """lerobot-teleoperate's loop, with the cues lerobot-record would send: the cube ends in the bin."""
    robot, leader = SOFollower(follower_config(rig, calibration_dir)), SOLeader(leader_config(rig, calibration_dir))
    leader.connect()
    robot.connect()
    rig.client.leader("expert")
    try:
        rig.client.cue("reset")
        rig.client.cue("episode")
        status = rig.client.status()
        until = status["sim_time_s"] + 8.0  # the 6.6 s demonstration, and time for the cube to drop
        while status["sim_time_s"] < until and not status["scene"]["task_done"]:
            robot.send_action(leader.get_action())
            time.sleep(1 / 30)
            status = rig.client.status()
        assert status["scene"]["task_done"]
    finally:
        rig.client.leader("hand")
        robot.disconnect()
        leader.disconnect()


def test_an_unplugged_motor_is_missing_from_the_bus_until_plugged_back(rig, calibration_dir):
    bus = SOFollower(follower_config(rig, calibration_dir)).bus
    rig.client.unplug("follower", "elbow_flex")
    try:
        with pytest.raises(RuntimeError, match=r"Missing motor IDs:\n  - 3 "):  # elbow_flex is motor 3
            bus.connect()
        bus.disconnect(disable_torque=False)  # the port stays open after a failed check
    finally:
        rig.client.plug("follower", "elbow_flex")
    bus.connect()
    bus.disconnect()


def test_measurements(rig, calibration_dir):
    """Bus round trip, frame times and the rig's idle CPU: printed, not asserted (they depend on the machine's load)."""
    robot = SOFollower(follower_config(rig, calibration_dir))
    robot.bus.connect()
    start = time.perf_counter()
    for _ in range(100):
        robot.bus.sync_read("Present_Position")
    sync_read_ms = (time.perf_counter() - start) * 10
    robot.bus.disconnect()
    frame_ms = {}
    for height, width in ((96, 128), (480, 640)):
        rig.client.frame("front", width, height)
        start = time.perf_counter()
        for _ in range(20):
            rig.client.frame("front", width, height)
        frame_ms[(height, width)] = (time.perf_counter() - start) * 50
    cpu_percent = idle_cpu_percent(rig.process.pid, seconds=2.0)
    print(f"\nsync_read of 6 motors: {sync_read_ms:.2f} ms; frame 96x128: {frame_ms[(96, 128)]:.2f} ms, "
          f"480x640: {frame_ms[(480, 640)]:.2f} ms; idle rig: {cpu_percent:.1f} % of one core")


def idle_cpu_percent(pid: int, seconds: float) -> float:
    """CPU time a process used over ``seconds`` of wall time, from /proc (user + system ticks)."""
    def ticks() -> int:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])

    before = ticks()
    time.sleep(seconds)
    return (ticks() - before) / (100 * seconds) * 100  # Linux counts 100 ticks per second


def test_a_restarted_rig_is_the_same_arm_and_reset_makes_it_new(rig, state, calibration_dir):
    leader = SOLeader(leader_config(rig, calibration_dir))
    leader.connect()
    rig.process.kill()  # no chance to save at shutdown: the calibration was saved when it was written
    rig.process.wait()
    # lerobot-teleoperate's loop, then its clean-up: the last error says what happened, not termios.
    with pytest.raises(RigNotRunning, match="has stopped"):
        leader.get_action()
    with pytest.raises(RigNotRunning, match="start it with: python -m course_lib.sim.rig"):
        leader.disconnect()
    with start_rig(state) as again:
        robot = SOFollower(follower_config(again, calibration_dir))
        robot.bus.connect()
        assert robot.bus.is_calibrated
        observed = robot.bus.sync_read("Present_Position")
        body, gripper = worst_errors({f"{m}.pos": v for m, v in observed.items()}, again.client.truth("follower"))
        assert body < BODY_TOLERANCE_DEG and gripper < GRIPPER_TOLERANCE
        robot.bus.disconnect()
    with start_rig(state, extra_args=["--reset"]) as factory_fresh:
        robot = SOFollower(follower_config(factory_fresh, calibration_dir))
        robot.bus.connect()
        assert not robot.bus.is_calibrated
        robot.bus.disconnect()
