"""What changes when the course drives a real SO-100 (``COURSE_HARDWARE=1``) instead of the simulator.

Very little, on purpose: the robot, leader and camera flags of LeRobot's commands, a check that
the arm's motors answer, and running a trained policy with ``lerobot-rollout`` instead of in the
simulator. Everything else in a notebook is the same for both.

The simulated rig (``python -m course_lib.sim.rig``) serves a Feetech servo bus on virtual serial
ports, so these paths run through LeRobot's real ``so100_follower``/``so100_leader`` drivers in CI
too: set ``COURSE_CAMERA_TYPE=so100_rig`` for its cameras, as the rig's start-up message says.
"""

from __future__ import annotations

from pathlib import Path

from course_lib.config import CourseConfig
from course_lib.sim.units import MOTOR_NAMES

FOLLOWER_ID = "follower"
LEADER_ID = "leader"
"""The ``--robot.id`` / ``--teleop.id`` the course uses: LeRobot files each arm's calibration under its id."""
STS3215_MODEL_NUMBER = 777


def camera_specs(course: CourseConfig, cameras: tuple[str, ...], height: int, width: int) -> str:
    """The ``--robot.cameras`` value for a real arm: USB cameras by index, or the rig's simulated ones."""
    if course.camera_type == "so100_rig":
        specs = [f"{name}: {{type: so100_rig, name: {name}, width: {width}, height: {height}, fps: 30}}"
                 for name in cameras]
    else:
        specs = [f"{name}: {{type: opencv, index_or_path: {index}, width: {width}, height: {height}, fps: 30}}"
                 for index, name in enumerate(cameras)]
    return "{" + ", ".join(specs) + "}"


def follower_flags(course: CourseConfig, cameras: tuple[str, ...], height: int, width: int) -> list[str]:
    """``--robot.*`` flags of the real follower arm (LeRobot's ``so100_follower`` driver)."""
    return ["--robot.type=so100_follower", f"--robot.port={course.robot_port}", f"--robot.id={FOLLOWER_ID}",
            f"--robot.cameras={camera_specs(course, cameras, height, width)}"]


def leader_flags(course: CourseConfig) -> list[str]:
    """``--teleop.*`` flags of the real leader arm; it is needed to record or teleoperate."""
    if not course.leader_port:
        raise ValueError("recording on hardware needs the leader arm's port too: set COURSE_LEADER_PORT "
                         "(find it with `lerobot-find-port`)")
    return ["--teleop.type=so100_leader", f"--teleop.port={course.leader_port}", f"--teleop.id={LEADER_ID}"]


def lerobot_rollout_command(course: CourseConfig, checkpoint: Path, task: str, duration_s: float,
                            cameras: tuple[str, ...], height: int, width: int) -> list[str]:
    """Run a trained policy on the real arm for ``duration_s`` seconds with ``lerobot-rollout``.

    ``checkpoint`` is a folder holding ``pretrained_model`` (what ``course_lib.train`` saves) or the
    ``pretrained_model`` folder itself. The cameras must be the ones the policy was trained on, with
    the same names and size. A real arm cannot tell whether the cube reached the bin: you judge each
    run, as on any robot outside a simulator.
    """
    model = checkpoint if checkpoint.name == "pretrained_model" else checkpoint / "pretrained_model"
    if not (model / "config.json").is_file():
        raise FileNotFoundError(f"no trained policy at {model}: pass the best checkpoint that training reported")
    return ["lerobot-rollout", "--strategy.type=base", f"--policy.path={model}",
            *follower_flags(course, cameras, height, width),
            f"--task={task}", f"--duration={duration_s}", "--play_sounds=false", "--display_data=false"]


def check_arm(port: str, role: str) -> tuple[bool, str]:
    """Ping the six STS3215 motors of an SO-100 arm on ``port``; return (all answered, what was found).

    It opens the port with LeRobot's own Feetech bus, asks each motor id 1–6 for its model number
    and reads the supply voltage, so a wrong port, a missing motor (a loose cable, a motor whose id
    was never set) or a flat power supply shows here, before a calibration or a recording fails.
    """
    from lerobot.motors import Motor, MotorNormMode
    from lerobot.motors.feetech import FeetechMotorsBus

    motors = {name: Motor(index + 1, "sts3215", MotorNormMode.DEGREES) for index, name in enumerate(MOTOR_NAMES)}
    bus = FeetechMotorsBus(port=port, motors=motors)
    try:
        bus.connect(handshake=False)
    except ConnectionError:
        return False, f"cannot open {port} for the {role} arm: check the cable and the port (`lerobot-find-port`)"
    try:
        models = {name: bus.ping(name) for name in MOTOR_NAMES}
        missing = [f"{name} (id {motors[name].id})" for name, model in models.items() if model is None]
        wrong = [name for name, model in models.items() if model not in (None, STS3215_MODEL_NUMBER)]
        if missing or wrong:
            problems = [f"no answer from {', '.join(missing)}"] if missing else []
            problems += [f"not an STS3215: {', '.join(wrong)}"] if wrong else []
            return False, (f"{role} arm on {port}: {'; '.join(problems)}. Check the motor cables and power; a new "
                           f"motor needs its id set once with `lerobot-setup-motors`")
        volts = [bus.read("Present_Voltage", name, normalize=False) / 10 for name in MOTOR_NAMES]
        return True, f"{role} arm on {port}: 6/6 STS3215 motors answer, supply {min(volts):.1f}–{max(volts):.1f} V"
    finally:
        bus.disconnect(disable_torque=False)
