"""Calibrate an SO-100 arm with LeRobot's own ``lerobot-calibrate``, then measure what it bought.

A Feetech STS3215 servo reports its shaft as a tick count, 0-4095 per turn, counted from wherever
its horn happened to sit when the arm was assembled. A raw reading says nothing about the joint's
angle until two facts are known per motor: the count at the middle of the joint's travel (stored
in the motor as a *homing offset*, so that the middle then reads 2047) and the counts at both ends
(the *range of motion*, stored as position limits). ``lerobot-calibrate`` measures both while a
person moves the arm, and saves them in a JSON file that LeRobot loads on every connect.

On the simulated rig (``course_lib.sim.rig``) a scripted hand plays that person, and the rig's
ground truth tells how good the result is, which no real arm can.

- ``files``: where LeRobot keeps calibration files, reading them safely, deliberately wrong ones.
- ``scripted_hand``: the real ``lerobot-calibrate``, its prompts answered by moving the rig's joints.
- ``measure``: LeRobot's readings against the simulator's truth, and teleoperation.
- ``exercises``: the self-checks of notebook 01.
"""

from course_lib.calibration.files import (
    calibrate_command,
    calibration_path,
    factory_calibration,
    load_calibration,
    real_arm_commands,
    real_arm_files,
    shifted_calibration,
)
from course_lib.calibration.measure import (
    CHECK_POSES,
    HOME_POSE,
    TOLERANCES,
    apply_calibration,
    as_action,
    make_follower,
    make_leader,
    plot_reading_errors,
    reading_errors,
    still_reading,
    teleoperate,
    within_tolerance,
)
from course_lib.calibration.scripted_hand import CalibrationRun, calibrate_with_scripted_hand, terminal_screen

__all__ = [
    "CHECK_POSES", "HOME_POSE", "TOLERANCES", "CalibrationRun", "apply_calibration", "as_action", "calibrate_command",
    "calibrate_with_scripted_hand", "calibration_path", "factory_calibration", "load_calibration", "make_follower",
    "make_leader", "plot_reading_errors", "reading_errors", "real_arm_commands", "real_arm_files",
    "shifted_calibration", "still_reading", "teleoperate", "terminal_screen", "within_tolerance",
]
