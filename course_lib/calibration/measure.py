"""How good is a calibration? LeRobot's reading of the rig's arms, compared with the simulator's truth.

On a real arm nothing tells the true angle, so a calibration is judged by eye. The rig knows it:
``RigClient.truth(arm)`` gives every joint in LeRobot's units, which is what a perfect calibration
would read. The drivers here are LeRobot's own ``SO100Follower`` and ``SO100Leader``, as
``lerobot-record`` and ``lerobot-teleoperate`` build them.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from lerobot.motors import MotorCalibration
from lerobot.robots import Robot
from lerobot.robots.so_follower import SO100Follower, SO100FollowerConfig
from lerobot.teleoperators.so_leader import SO100Leader, SO100LeaderConfig
from matplotlib.figure import Figure

from course_lib.calibration.files import calibration_path
from course_lib.calibration.scripted_hand import HAND_SPEED_DEG_S
from course_lib.plots import show_once
from course_lib.sim.units import FEATURE_NAMES, MOTOR_NAMES

TOLERANCES: dict[str, float] = {motor: 0.5 for motor in MOTOR_NAMES} | {"gripper": 1.0}
"""What a good calibration reads within: half a degree per body joint, one unit of the gripper's 0-100."""
# Poses that reach far into every joint's range without the arm touching the table, the bin or itself.
CHECK_POSES: list[dict[str, float]] = [dict(zip(MOTOR_NAMES, map(float, pose))) for pose in (
    (-80, -90, 80, -70, -120, 10), (80, -60, -40, 80, 120, 90), (40, 20, -80, -80, 60, 40),
    (-40, -70, 30, 70, -60, 70), (0, -25, 15, 85, 0, 30))]
HOME_POSE = CHECK_POSES[-1]  # the simulator's home: jaws above the table, part open
STILL = 0.01  # degrees: a joint that moved less than this between two looks is standing still


def make_follower(port: str, arm_id: str, calibration_dir: Path | str) -> SO100Follower:
    """LeRobot's SO-100 follower driver, with its calibration file in ``calibration_dir``."""
    folder = calibration_path(calibration_dir, "robot", arm_id).parent
    return SO100Follower(SO100FollowerConfig(port=port, id=arm_id, calibration_dir=folder))


def make_leader(port: str, arm_id: str, calibration_dir: Path | str) -> SO100Leader:
    """LeRobot's SO-100 leader driver, with its calibration file in ``calibration_dir``."""
    folder = calibration_path(calibration_dir, "teleop", arm_id).parent
    return SO100Leader(SO100LeaderConfig(port=port, id=arm_id, calibration_dir=folder))


def as_action(pose: dict[str, float]) -> dict[str, float]:
    """A pose by motor name as LeRobot's action: ``{"shoulder_pan.pos": ..., ...}``."""
    return {f"{motor}.pos": value for motor, value in pose.items()}


def apply_calibration(device: SO100Follower | SO100Leader, calibration: dict[str, MotorCalibration]) -> None:
    """Write ``calibration`` into the motors and the driver, torque off meanwhile as in LeRobot's own
    calibrate (a servo keeps EEPROM writes only while unlocked); the follower's torque comes back on."""
    device.bus.disable_torque()
    device.bus.write_calibration(calibration)
    if isinstance(device, Robot):
        device.bus.enable_torque()


def reading_errors(device: SO100Follower | SO100Leader, rig_client, poses: list[dict[str, float]] = CHECK_POSES,
                   by_hand: bool = False, settle_timeout_s: float = 3.0) -> dict[str, float]:
    """Per joint, the largest gap between what LeRobot reads and the simulator's truth over ``poses``.

    The follower goes there with ``send_action`` (its motors at work) unless ``by_hand``; an
    uncalibrated arm cannot be sent anywhere meaningful, and the leader has no motor power, so
    those are moved by hand. Degrees; the gripper in its 0-100 units.
    """
    arm = "follower" if isinstance(device, Robot) else "leader"
    by_hand = by_hand or arm == "leader"
    if by_hand:
        device.bus.disable_torque()
    worst = dict.fromkeys(MOTOR_NAMES, 0.0)
    for pose in poses:
        if by_hand:
            rig_client.move_by_hand(arm, pose, speed_deg_s=HAND_SPEED_DEG_S)
        else:
            device.send_action(as_action(pose))
        reading, truth = still_reading(device, rig_client, settle_timeout_s)
        worst = {motor: max(worst[motor], abs(reading[motor] - truth[motor])) for motor in MOTOR_NAMES}
    if by_hand and arm == "follower":
        device.bus.enable_torque()
    return worst


def still_reading(device: SO100Follower | SO100Leader, rig_client,
                  timeout_s: float = 3.0) -> tuple[dict[str, float], dict[str, float]]:
    """LeRobot's reading and the truth, once the arm stands still (or ``timeout_s`` has passed).

    The reading is taken between two equal looks at the truth: a moving arm would be read and
    looked at in different places, and the gap would be motion, not calibration.
    """
    arm, read = ("follower", device.get_observation) if isinstance(device, Robot) else ("leader", device.get_action)
    deadline, before = time.monotonic() + timeout_s, rig_client.truth(arm)
    while True:
        time.sleep(0.1)
        reading, after = read(), rig_client.truth(arm)
        if max(abs(after[m] - before[m]) for m in MOTOR_NAMES) < STILL or time.monotonic() > deadline:
            return {motor: reading[f"{motor}.pos"] for motor in MOTOR_NAMES}, after
        before = after


def within_tolerance(errors: dict[str, float]) -> bool:
    """Every joint reads within its :data:`TOLERANCES`."""
    return all(error < TOLERANCES[motor] for motor, error in errors.items())


def plot_reading_errors(before: dict[str, float], after: dict[str, float],
                        labels: tuple[str, str] = ("uncalibrated", "calibrated")) -> Figure:
    """Bars per joint on a log scale, since the errors span from hundreds of degrees to hundredths."""
    x = np.arange(len(MOTOR_NAMES))
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for shift, errors, label in ((-0.2, before, labels[0]), (0.2, after, labels[1])):
        ax.bar(x + shift, [max(errors[motor], 1e-3) for motor in MOTOR_NAMES], width=0.4, label=label)
    ax.axhline(TOLERANCES["shoulder_pan"], color="black", linestyle="--", linewidth=1, label="tolerance 0.5°")
    ax.set(yscale="log", ylabel="max |reading − truth|\n(degrees; gripper 0-100)")
    ax.set_xticks(x, MOTOR_NAMES)
    ax.legend(fontsize="small")
    return show_once(fig)


def teleoperate(leader: SO100Leader, follower: SO100Follower, rig_client, waypoints: list[dict[str, float]],
                seconds_per_waypoint: float = 2.0, fps: int = 30) -> dict[str, np.ndarray]:
    """The loop at the heart of ``lerobot-teleoperate``: read the leader, send that to the follower.

    The rig's hand moves the leader through ``waypoints``. Returns, per frame, the time, the action
    sent (the leader's reading) and the follower's reading, as ``plots.plot_state_vs_action`` takes them.
    """
    trace: dict[str, list] = {"timestamp": [], "action": [], "state": []}
    frames_per_waypoint = round(seconds_per_waypoint * fps)
    start = time.perf_counter()
    for step in range(len(waypoints) * frames_per_waypoint):
        if step % frames_per_waypoint == 0:
            rig_client.hand("leader", waypoints[step // frames_per_waypoint])
        action = follower.send_action(leader.get_action())
        observation = follower.get_observation()
        trace["timestamp"].append(time.perf_counter() - start)
        trace["action"].append([action[name] for name in FEATURE_NAMES])
        trace["state"].append([observation[name] for name in FEATURE_NAMES])
        time.sleep(max(0.0, start + (step + 1) / fps - time.perf_counter()))
    return {key: np.asarray(values) for key, values in trace.items()}
