"""Conversions between LeRobot's SO-100 units and the simulator's joint values.

LeRobot's ``so100_follower`` (with ``use_degrees=True``) reports the five body joints in degrees,
measured from the middle of each joint's calibrated range, and the gripper on a 0-100 scale
(0 = closed, 100 = fully open). MuJoCo works in radians. Keeping every policy, dataset and
teleoperator in LeRobot units means the same code can later drive the real arm.
"""

import numpy as np

MOTOR_NAMES: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
    "gripper",
)
FEATURE_NAMES: list[str] = [f"{motor}.pos" for motor in MOTOR_NAMES]

GRIPPER_INDEX = MOTOR_NAMES.index("gripper")

# Jaw angle (radians) that LeRobot's gripper value 100 ("fully open") corresponds to.
JAW_OPEN_RAD = np.pi / 2

# Joint limits in LeRobot units, like the real arm's calibrated ranges. The simulator's MJCF uses
# the same limits, converted to radians.
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "shoulder_pan": (-110.0, 110.0),
    "shoulder_lift": (-100.0, 100.0),
    "elbow_flex": (-97.0, 97.0),
    "wrist_flex": (-100.0, 100.0),
    "wrist_roll": (-160.0, 160.0),
    "gripper": (0.0, 100.0),
}
LOWER_LIMITS = np.array([JOINT_LIMITS[m][0] for m in MOTOR_NAMES])
UPPER_LIMITS = np.array([JOINT_LIMITS[m][1] for m in MOTOR_NAMES])


def lerobot_to_sim(q: np.ndarray) -> np.ndarray:
    """Convert ``(..., 6)`` LeRobot joint values (degrees, gripper 0-100) to joint radians."""
    q = np.asarray(q, dtype=np.float64)
    sim = np.deg2rad(q)
    sim[..., GRIPPER_INDEX] = q[..., GRIPPER_INDEX] / 100.0 * JAW_OPEN_RAD
    return sim


def sim_to_lerobot(q_sim: np.ndarray) -> np.ndarray:
    """Convert ``(..., 6)`` joint radians to LeRobot units (degrees, gripper 0-100)."""
    q_sim = np.asarray(q_sim, dtype=np.float64)
    q = np.rad2deg(q_sim)
    q[..., GRIPPER_INDEX] = q_sim[..., GRIPPER_INDEX] / JAW_OPEN_RAD * 100.0
    return q


# Values this close past a limit are rounding noise from degree/radian round trips, not clipping.
CLIP_TOLERANCE = 1e-6


def clip_to_limits(q: np.ndarray) -> tuple[np.ndarray, int]:
    """Clip LeRobot joint values to ``JOINT_LIMITS``; also return how many values were clipped."""
    clipped = np.clip(q, LOWER_LIMITS, UPPER_LIMITS)
    return clipped, int(np.count_nonzero(np.abs(clipped - q) > CLIP_TOLERANCE))
