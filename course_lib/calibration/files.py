"""Calibration files: where LeRobot keeps them, what they hold, and which mistakes to refuse.

``lerobot-calibrate`` saves one JSON file per arm, filed by kind, driver and id:
``$HF_LEROBOT_CALIBRATION/robots/so_follower/<id>.json`` for a follower (a *robot*) and
``teleoperators/so_leader/<id>.json`` for a leader (a *teleoperator*). Per motor it holds the
motor's bus id, the drive mode (direction; 0 on every SO-100 motor), the homing offset and the
range of motion in ticks. LeRobot finds the file again from the ``--robot.id``/``--teleop.id``
alone, so one id per physical arm, always the same, is what keeps an arm and its file together.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

import draccus
from lerobot.motors import MotorCalibration

from course_lib.config import CourseConfig
from course_lib.hardware import FOLLOWER_ID, LEADER_ID
from course_lib.sim.units import MOTOR_NAMES

Kind = Literal["robot", "teleop"]
ARM_OF_KIND: dict[str, str] = {"robot": "follower", "teleop": "leader"}
DEVICE_TYPE: dict[str, str] = {"robot": "so100_follower", "teleop": "so100_leader"}
# Below HF_LEROBOT_CALIBRATION, LeRobot files a calibration by kind, then by the driver's name.
CALIBRATION_SUBDIR: dict[str, Path] = {"robot": Path("robots/so_follower"), "teleop": Path("teleoperators/so_leader")}
MAX_TICK = 4095  # the highest reading of a 4096-step encoder; LeRobot's degrees are (ticks - mid) * 360 / MAX_TICK
DEFAULT_REAL_PORTS: dict[str, str] = {"robot": "/dev/ttyACM1", "teleop": "/dev/ttyACM0"}


def calibration_path(calibration_dir: Path | str, kind: Kind, arm_id: str) -> Path:
    """The file ``lerobot-calibrate`` writes for ``arm_id`` when ``HF_LEROBOT_CALIBRATION=calibration_dir``."""
    return Path(calibration_dir) / CALIBRATION_SUBDIR[kind] / f"{arm_id}.json"


def calibrate_command(kind: Kind, port: str, arm_id: str) -> list[str]:
    """``lerobot-calibrate`` for one arm: the follower is a *robot*, the leader a *teleoperator*."""
    return ["lerobot-calibrate", f"--{kind}.type={DEVICE_TYPE[kind]}", f"--{kind}.port={port}", f"--{kind}.id={arm_id}"]


def load_calibration(path: Path | str, kind: Kind | None = None,
                     arm_id: str | None = None) -> dict[str, MotorCalibration]:
    """Read a calibration file as LeRobot does, with errors that name the fix.

    ``kind`` and ``arm_id`` say which arm the caller means: a file LeRobot filed for another arm
    is refused, because another arm's offsets turn every reading into nonsense.
    """
    path = Path(path)
    command = " ".join(calibrate_command(kind, "<port>", arm_id or path.stem)) if kind else "lerobot-calibrate"
    fix = f"run {command} for this arm (again)"
    if not path.is_file():
        raise FileNotFoundError(f"no calibration file at {path}: {fix}")
    if kind:
        _check_filed_for(path, kind, arm_id, fix)
    try:
        with open(path) as file:
            calibration = draccus.load(dict[str, MotorCalibration], file)
    except Exception as error:  # bad JSON or foreign fields: draccus raises several kinds of error
        raise ValueError(f"{path} is not a LeRobot calibration file ({type(error).__name__}: {error}); {fix}") from None
    if set(calibration) != set(MOTOR_NAMES):
        raise ValueError(f"{path} calibrates the motors {sorted(calibration)}, not an SO-100's; {fix}")
    if empty := [motor for motor, c in calibration.items() if not 0 <= c.range_min < c.range_max <= MAX_TICK]:
        raise ValueError(f"{path}: the range of {', '.join(empty)} is empty or impossible; {fix}")
    return calibration


def _check_filed_for(path: Path, kind: Kind, arm_id: str | None, fix: str) -> None:
    """Refuse a file that LeRobot filed for another kind of arm, or under another id."""
    filed_as = "/".join(path.parent.parts[-2:])
    if filed_as != CALIBRATION_SUBDIR[kind].as_posix() or arm_id not in (None, path.stem):
        wanted = f"the {DEVICE_TYPE[kind]}" + (f" {arm_id!r}" if arm_id else "")
        raise ValueError(f"{path} is the calibration of {filed_as} {path.stem!r}, not of {wanted}: every arm has "
                         f"its own file. To make it, {fix}")


def factory_calibration() -> dict[str, MotorCalibration]:
    """What a motor holds fresh from the factory: no homing offset, the whole turn as its range.

    Read through it, raw ticks become degrees with nothing known of the arm: tick 2047 is "0°".
    """
    return {motor: MotorCalibration(id=motor_id, drive_mode=0, homing_offset=0, range_min=0, range_max=MAX_TICK)
            for motor_id, motor in enumerate(MOTOR_NAMES, start=1)}


def shifted_calibration(calibration: dict[str, MotorCalibration], ticks: int = 300,
                        motors: tuple[str, ...] = MOTOR_NAMES) -> dict[str, MotorCalibration]:
    """``calibration`` with the homing offsets of ``motors`` off by ``ticks`` (300 ticks ≈ 26°)."""
    return {motor: replace(c, homing_offset=c.homing_offset + ticks) if motor in motors else c
            for motor, c in calibration.items()}


def real_arm_commands(config: CourseConfig) -> list[str]:
    """The commands that calibrate and try a real SO-100 pair, with the configured ports (or the usual ones)."""
    ports = {"robot": config.robot_port or DEFAULT_REAL_PORTS["robot"],
             "teleop": config.leader_port or DEFAULT_REAL_PORTS["teleop"]}
    calibrate = [" ".join(calibrate_command(kind, ports[kind], arm_id))
                 for kind, arm_id in (("robot", FOLLOWER_ID), ("teleop", LEADER_ID))]
    teleoperate = (f"lerobot-teleoperate --robot.type=so100_follower --robot.port={ports['robot']} "
                   f"--robot.id={FOLLOWER_ID} --teleop.type=so100_leader --teleop.port={ports['teleop']} "
                   f"--teleop.id={LEADER_ID}")
    return ["lerobot-find-port", *calibrate, teleoperate]


def real_arm_files() -> dict[str, str]:
    """Per arm, where LeRobot keeps the real arm's calibration, and whether a usable file is there."""
    from lerobot.utils.constants import HF_LEROBOT_CALIBRATION  # read once, at import: the learner's setting

    report = {}
    for kind, arm_id in (("robot", FOLLOWER_ID), ("teleop", LEADER_ID)):
        path = calibration_path(HF_LEROBOT_CALIBRATION, kind, arm_id)
        try:
            load_calibration(path, kind, arm_id)
            report[ARM_OF_KIND[kind]] = f"✓ {path}"
        except (FileNotFoundError, ValueError) as error:
            report[ARM_OF_KIND[kind]] = f"✗ {error}"
    return report
