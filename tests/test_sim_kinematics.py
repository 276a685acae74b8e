"""The MJCF's geometry matches the real SO-100's link lengths and mass."""

import mujoco
import numpy as np
import pytest

from course_lib.sim import SO100Sim

UPPER_ARM, FOREARM, WRIST_TO_GRASP = 0.116, 0.135, 0.15


@pytest.fixture(scope="module")
def sim():
    return SO100Sim()


def _pose(sim: SO100Sim, **joints_deg: float) -> None:
    """Set joint angles directly (no physics) and recompute the kinematics."""
    sim.data.qpos[:] = sim.model.qpos0
    for name, value in joints_deg.items():
        sim.data.qpos[sim.model.joint(name).qposadr[0]] = np.deg2rad(value)
    mujoco.mj_kinematics(sim.model, sim.data)


def _anchor(sim: SO100Sim, joint: str) -> np.ndarray:
    return sim.data.xanchor[sim.model.joint(joint).id].copy()


def test_zero_pose_is_upper_arm_up_forearm_and_gripper_forward(sim):
    _pose(sim)
    shoulder = _anchor(sim, "shoulder_lift")
    np.testing.assert_allclose(_anchor(sim, "elbow_flex") - shoulder, [0, 0, UPPER_ARM], atol=1e-9)
    np.testing.assert_allclose(
        sim.data.site("grasp").xpos - shoulder, [FOREARM + WRIST_TO_GRASP, 0, UPPER_ARM], atol=1e-9
    )


def test_straight_arm_reaches_the_sum_of_the_link_lengths(sim):
    # Unbending the elbow by 90 degrees lines the forearm and gripper up with the upper arm.
    _pose(sim, elbow_flex=-90.0)
    reach = np.linalg.norm(sim.data.site("grasp").xpos - _anchor(sim, "shoulder_lift"))
    assert reach == pytest.approx(UPPER_ARM + FOREARM + WRIST_TO_GRASP, abs=1e-9)


def test_wrist_flex_to_grasp_point_is_15_cm_in_any_pose(sim):
    _pose(sim, shoulder_pan=30, shoulder_lift=20, elbow_flex=40, wrist_flex=-60, wrist_roll=90)
    distance = np.linalg.norm(sim.data.site("grasp").xpos - _anchor(sim, "wrist_flex"))
    assert distance == pytest.approx(WRIST_TO_GRASP, abs=1e-9)


def test_elbow_bent_down_90_degrees_points_forearm_at_the_table(sim):
    _pose(sim, elbow_flex=90.0)
    forearm = _anchor(sim, "wrist_flex") - _anchor(sim, "elbow_flex")
    np.testing.assert_allclose(forearm, [0, 0, -FOREARM], atol=1e-9)


def test_positive_pan_turns_the_arm_left(sim):
    _pose(sim, shoulder_pan=90.0)
    grasp = sim.data.site("grasp").xpos
    assert grasp[1] > 0.2 and abs(grasp[0]) < 1e-9


def test_arm_mass_is_about_610_grams(sim):
    arm_bodies = range(sim.model.body("base").id, sim.model.nbody)
    assert sum(sim.model.body_mass[b] for b in arm_bodies) == pytest.approx(0.61, abs=0.02)
