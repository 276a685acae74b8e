"""LeRobot units <-> simulator joint values."""

import numpy as np
import pytest

from course_lib.sim import FEATURE_NAMES, JOINT_LIMITS, MOTOR_NAMES, lerobot_to_sim, sim_to_lerobot


def test_names_match_lerobot_so100():
    assert MOTOR_NAMES == (
        "shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"
    )
    assert FEATURE_NAMES == [f"{m}.pos" for m in MOTOR_NAMES]
    assert list(JOINT_LIMITS) == list(MOTOR_NAMES)


def test_body_joints_are_degrees():
    sim = lerobot_to_sim(np.array([90.0, -45.0, 180.0, 0.0, 30.0, 0.0]))
    np.testing.assert_allclose(sim[:5], [np.pi / 2, -np.pi / 4, np.pi, 0.0, np.pi / 6])


@pytest.mark.parametrize("gripper, jaw", [(0.0, 0.0), (100.0, np.pi / 2), (50.0, np.pi / 4)])
def test_gripper_0_to_100_maps_to_jaw_radians(gripper, jaw):
    assert lerobot_to_sim(np.array([0, 0, 0, 0, 0, gripper]))[5] == pytest.approx(jaw)


def test_round_trip_is_vectorised_and_lossless():
    rng = np.random.default_rng(0)
    low = [JOINT_LIMITS[m][0] for m in MOTOR_NAMES]
    high = [JOINT_LIMITS[m][1] for m in MOTOR_NAMES]
    q = rng.uniform(low, high, size=(4, 10, 6))
    np.testing.assert_allclose(sim_to_lerobot(lerobot_to_sim(q)), q)
    assert lerobot_to_sim(q).shape == q.shape


def test_limits_match_the_mjcf_joint_ranges():
    from course_lib.sim import SO100Sim

    model = SO100Sim().model
    for name, (low, high) in JOINT_LIMITS.items():
        limits = np.zeros(6)
        limits[MOTOR_NAMES.index(name)] = 1.0
        expected = lerobot_to_sim(np.array([low, high])[:, None] * limits)[:, MOTOR_NAMES.index(name)]
        np.testing.assert_allclose(model.joint(name).range, expected, atol=1e-4)
