"""Self-checks for the exercises of notebook 01, in the style of ``course_lib.exercises``.

Each checker prints one line, ``✓`` right, ``✗`` wrong (with a hint) or ``…`` not attempted yet
(the answer is still ``None``), returns whether the answer is right, and never raises, so the
notebook always runs top to bottom. They live with the calibration code they check.
"""

from __future__ import annotations

import numpy as np
from lerobot.motors import MotorCalibration
from lerobot.robots.so_follower import SO100Follower

from course_lib.calibration.files import MAX_TICK, shifted_calibration
from course_lib.calibration.measure import apply_calibration
from course_lib.exercises import report_answer
from course_lib.sim.units import MOTOR_NAMES

BODY_MOTORS = tuple(motor for motor in MOTOR_NAMES if motor != "gripper")


def check_degrees(answer: float | None, raw_ticks: int, motor_calibration: MotorCalibration) -> bool:
    """Exercise 1: a raw reading turned into LeRobot's degrees by hand."""
    hint = ("LeRobot counts degrees from the middle of the range the calibration recorded, not from tick 0 or from "
            "range_min; a full turn is the encoder's 0 … 4095 ticks")
    if answer is None:
        return report_answer(None, "", hint)
    middle = (motor_calibration.range_min + motor_calibration.range_max) / 2
    expected = (raw_ticks - middle) * 360 / MAX_TICK
    success = f"{raw_ticks} ticks are {expected:.2f}°, as LeRobot reads them"
    return report_answer(abs(float(answer) - expected) < 0.01, success, hint)


def _sabotage(seed: int) -> tuple[str, int]:
    rng = np.random.default_rng(seed)
    return str(rng.choice(BODY_MOTORS)), int(rng.choice([-1, 1]) * rng.integers(150, 400))


def sabotage_one_joint(follower: SO100Follower, calibration: dict[str, MotorCalibration], seed: int) -> None:
    """Exercise 2: write ``calibration`` into the follower's motors with one joint's homing offset off."""
    motor, ticks = _sabotage(seed)
    apply_calibration(follower, shifted_calibration(calibration, ticks, motors=(motor,)))
    print("one joint of the follower now holds a wrong homing offset: which one?")


def check_sabotaged_joint(answer: str | None, seed: int) -> bool:
    """Exercise 2: the joint :func:`sabotage_one_joint` spoiled (with the same ``seed``)."""
    hint = ("measure with reading_errors(follower, rig.client), or compare follower.bus.read_calibration() "
            "with the file's values; the answer is a motor name such as 'elbow_flex'")
    if answer is None:
        return report_answer(None, "", hint)
    motor, ticks = _sabotage(seed)
    success = f"{motor}: its homing offset was {ticks:+d} ticks ({ticks * 360 / MAX_TICK:+.0f}°) off"
    return report_answer(answer == motor, success, hint)
