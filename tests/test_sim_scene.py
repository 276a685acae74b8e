"""SO100Sim: resets, actions, success detection, errors, rendering."""

import numpy as np
import pytest

from course_lib.sim import CAMERAS, CUBE_COLORS, JOINT_LIMITS, SO100Sim, ScriptedExpert, task_for
from course_lib.sim.scene import CUBE_HALF_SIZE, CUBE_RADIUS_RANGE, HOME_POSE


@pytest.fixture(scope="module")
def sim():
    return SO100Sim()


def test_reset_is_deterministic_per_seed(sim):
    sim.reset(seed=7)
    first = [sim.cube_pose(c) for c in CUBE_COLORS]
    sim.reset(seed=8)
    sim.reset(seed=7)
    np.testing.assert_array_equal(first, [sim.cube_pose(c) for c in CUBE_COLORS])
    np.testing.assert_allclose(sim.joint_positions(), HOME_POSE, atol=1e-9)


def test_cubes_start_reachable_apart_and_outside_the_bin(sim):
    for seed in range(50):
        sim.reset(seed=seed)
        red, blue = (sim.cube_pose(c)[:2] for c in CUBE_COLORS)
        assert np.linalg.norm(red - blue) > 3 * CUBE_HALF_SIZE
        for xy in (red, blue):
            assert CUBE_RADIUS_RANGE[0] <= np.linalg.norm(xy) <= CUBE_RADIUS_RANGE[1]
            assert np.max(np.abs(xy - sim.bin_center()[:2])) > 0.06
        assert not any(sim.is_success(c) for c in CUBE_COLORS)


def test_a_seed_lays_out_the_same_scene_as_it_always_has(sim):
    # Recorded before reset validation was added: datasets and evaluations are keyed by these seeds.
    sim.reset(seed=7)
    np.testing.assert_allclose(sim.cube_pose("red")[:2], [0.08724977103734743, 0.16879500691021498])
    np.testing.assert_allclose(sim.cube_pose("blue")[:2], [0.1332145417407954, -0.021051555295711653])
    sim.reset(seed=1, cube_color="blue", cube_xy=(0.15, 0.1))
    np.testing.assert_allclose(sim.cube_pose("red")[:2], [0.19932172639310244, -0.10465000230805123])


def test_cube_xy_pins_the_chosen_cube(sim):
    sim.reset(seed=1, cube_color="blue", cube_xy=(0.15, 0.1))
    np.testing.assert_allclose(sim.cube_pose("blue")[:3], [0.15, 0.1, CUBE_HALF_SIZE])


@pytest.mark.parametrize(
    ("cube_xy", "message"),
    [
        ((0.6, 0.0), r"0\.600 m from the shoulder-pan axis.*use a point 0\.09 to 0\.23 m"),
        ((0.05, 0.0), "outside the reachable region"),  # under the arm's base
        ((-0.15, 0.0), r"at 180\.0 degrees.*-45 to 75 degrees"),  # behind the arm
        ((0.17, -0.15), r"0\.227 m .* -41\.4 degrees.*from the bin centre \(0\.09, -0\.16\)"),  # at the bin
        ((np.inf, 0.1), "two finite numbers"),
        ((0.15,), "two finite numbers"),
        ("near", "two finite numbers"),
    ],
)
def test_unreachable_or_malformed_cube_xy_is_refused_before_the_scene_changes(sim, cube_xy, message):
    sim.reset(seed=2)
    before = sim.data.qpos.copy()
    with pytest.raises(ValueError, match=message):
        sim.reset(seed=3, cube_xy=cube_xy)
    np.testing.assert_array_equal(sim.data.qpos, before)


def test_out_of_range_actions_are_clipped_and_counted(sim):
    sim.reset(seed=0)
    action = HOME_POSE.copy()
    action[0] = 500.0  # shoulder_pan far past its limit
    action[5] = -20.0  # gripper below "closed"
    assert sim.apply_action(action) == 2
    assert sim.apply_action(HOME_POSE) == 0
    sim.apply_action(action)
    sim.advance(1.0)
    assert sim.joint_positions()[0] == pytest.approx(JOINT_LIMITS["shoulder_pan"][1], abs=2.0)


def test_nan_action_raises_a_clear_error(sim):
    action = HOME_POSE.copy()
    action[2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf.*elbow_flex"):
        sim.apply_action(action)


def test_wrong_action_shape_raises(sim):
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        sim.apply_action(np.zeros(5))


def test_unknown_color_and_camera_list_the_valid_ones(sim):
    with pytest.raises(ValueError, match="red, blue"):
        sim.cube_pose("ultraviolet")
    with pytest.raises(ValueError, match="red, blue"):
        sim.reset(seed=0, cube_color="ultraviolet")
    with pytest.raises(ValueError, match="front, wrist"):
        sim.render("top")


def test_task_text():
    assert task_for("blue") == "pick the blue cube and place it in the bin"


@pytest.mark.parametrize("camera", CAMERAS)
@pytest.mark.parametrize("height, width", [(96, 128), (480, 640)])
def test_render_shapes(sim, camera, height, width):
    sim.reset(seed=0)
    image = sim.render(camera, height, width)
    assert image.shape == (height, width, 3) and image.dtype == np.uint8
    assert image.std() > 10  # not a blank frame


def test_cube_on_the_table_is_not_a_success(sim):
    sim.reset(seed=3)
    sim.advance(0.3)
    assert not sim.is_success("red")


def test_cube_released_in_the_bin_is_a_success(sim):
    sim.reset(seed=3, cube_color="red")
    bin_xy = sim.bin_center()[:2]
    adr = sim.model.joint("red_cube_joint").qposadr[0]
    sim.data.qpos[adr : adr + 3] = (*bin_xy, sim.bin_floor_height() + CUBE_HALF_SIZE + 0.005)
    sim.advance(0.3)
    assert sim.is_success("red")
    assert not sim.is_success("blue")


def test_cube_held_low_in_the_bin_is_not_a_success(sim):
    sim.reset(seed=4, cube_color="blue")
    expert = ScriptedExpert(sim, "blue")
    closed_once = False
    while True:  # follow the expert until the moment it starts opening over the bin
        command = expert.act()
        closed_once |= command[5] == 0.0
        if closed_once and command[5] > 0.0:
            break
        sim.apply_action(command)
        sim.advance(sim.control_dt)
    assert np.max(np.abs(sim.cube_pose("blue")[:2] - sim.bin_center()[:2])) < 0.04
    assert sim.cube_pose("blue")[2] < sim.bin_floor_height() + 1.6 * CUBE_HALF_SIZE  # low enough
    assert sim.cube_touches_jaws("blue")
    assert not sim.is_success("blue")
    while not expert.done:  # letting go turns it into a success
        sim.apply_action(expert.act())
        sim.advance(sim.control_dt)
    assert sim.is_success("blue")
