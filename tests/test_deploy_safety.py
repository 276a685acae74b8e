"""The deployment safety filter and chunk handling: fault injection, workspace, watchdog, e-stop."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from course_lib.deploy.chunking import ChunkQueue, EmaSmoother
from course_lib.deploy.safety import INTERVENTION_KINDS, SafetyConfig, SafetyFilter
from course_lib.deploy.workspace import ForwardKinematics, arm_contact_force, scene_keep_out_boxes
from course_lib.sim.expert import ScriptedExpert
from course_lib.sim.scene import HOME_POSE, SO100Sim
from course_lib.sim.units import LOWER_LIMITS, UPPER_LIMITS

# Poses found with the course's IK (course_lib.sim.expert.ArmIK), gripper pointing down; each test
# first checks with FK that the pose really puts the grasp point where its name says.
IN_BIN = np.array([-60.6, 11.4, 3.1, 75.5, 0.0, 30.0])  # grasp point (0.09, -0.16, 0.03): bin centre, 3 cm up
IN_BIN_WALL = np.array([-49.3, 25.8, -11.0, 75.2, 0.0, 30.0])  # (0.1375, -0.16, 0.02): inside the +x wall
OUTSIDE_BIN_WALL = np.array([-43.3, 36.6, -30.9, 84.4, 0.0, 30.0])  # (0.17, -0.16, 0.03): past the +x wall
UNDER_TABLE = np.array([0.0, 7.5, 31.5, 51.0, 0.0, 30.0])  # (0.15, 0, -0.02): 2 cm into the table

NO_WORKSPACE = {"min_grasp_height_m": -math.inf, "keep_out_boxes": ()}


@pytest.fixture(scope="module")
def fk() -> ForwardKinematics:
    return ForwardKinematics()


@pytest.fixture(scope="module")
def sim() -> SO100Sim:
    return SO100Sim()


def kinds(safe_action) -> list[str]:
    return [intervention.kind for intervention in safe_action.interventions]


def box(name: str):
    return next(b for b in scene_keep_out_boxes() if b.name == name)


# ----- fault injection -----------------------------------------------------------------------
def test_injected_faults_are_all_caught_and_counted_exactly(fk):
    """1000 actions, 10 % each NaN, out of range and too fast: every one caught, counted once.

    The clean commands wander just above the lower joint limits, within half a max_step of them,
    so that clipping an out-of-range value to its limit is itself a legal step: each fault then
    triggers exactly one rule, and the counters must equal what was injected. Faults never follow
    each other, so the clean step after a too-fast one brings the arm back into that band.
    """
    config = SafetyConfig(**NO_WORKSPACE)
    max_step = np.array(config.max_step)
    band_top = LOWER_LIMITS + 0.5 * max_step
    safety = SafetyFilter(config, fk)
    rng = np.random.default_rng(0)
    injected = {"nan": 0, "joint_limit": 0, "velocity": 0}
    last = LOWER_LIMITS + 0.25 * max_step
    previous_kind = "clean"
    for tick in range(1000):
        kind = "clean" if previous_kind != "clean" else rng.choice(["clean"] * 7 + list(injected))
        clean = np.clip(last + rng.uniform(-0.5, 0.5, 6) * max_step, LOWER_LIMITS, band_top)
        action, joint = clean.copy(), rng.integers(6)
        if kind == "nan":
            action[joint] = rng.choice([np.nan, np.inf, -np.inf])
        elif kind == "joint_limit":
            action[joint] = LOWER_LIMITS[joint] - rng.uniform(1.0, 1000.0)
        elif kind == "velocity":
            action[joint] = last[joint] + rng.uniform(1.5, 5.0) * max_step[joint]
        result = safety.filter(action, last, tick / 30)
        out = result.action

        assert np.all(np.isfinite(out))
        assert np.all(out >= LOWER_LIMITS) and np.all(out <= UPPER_LIMITS)
        assert np.all(np.abs(out - last) <= max_step + 1e-9)
        if kind == "clean":
            assert result.interventions == []
        else:
            injected[kind] += 1
            assert kinds(result) == [kind]
        np.testing.assert_allclose(out, _expected_output(kind, clean, last, joint, max_step), atol=1e-9)
        last, previous_kind = out, kind

    assert min(injected.values()) > 50
    assert safety.counts == {kind: injected.get(kind, 0) for kind in INTERVENTION_KINDS}
    assert len(safety.log) == sum(injected.values())


def _expected_output(
    kind: str, clean: np.ndarray, last: np.ndarray, joint: int, max_step: np.ndarray
) -> np.ndarray:
    """What the filter must send for an action built from ``clean`` with fault ``kind`` at ``joint``."""
    if kind == "nan":
        return last  # held
    expected = clean.copy()
    if kind == "joint_limit":
        expected[joint] = LOWER_LIMITS[joint]  # clipped into range
    elif kind == "velocity":
        expected[joint] = last[joint] + max_step[joint]  # one max_step towards the target
    return expected


def test_out_of_range_and_velocity_interventions_name_the_joint(fk):
    safety = SafetyFilter(SafetyConfig(**NO_WORKSPACE), fk)
    result = safety.filter(HOME_POSE + [0, 0, 0, 30, 0, 0], HOME_POSE, 0.0)  # wrist_flex 115: out of range
    (clip, step) = result.interventions
    assert (clip.kind, clip.joint) == ("joint_limit", "wrist_flex")
    assert "115.00 clipped to 100.00" in clip.detail
    assert (step.kind, step.joint) == ("velocity", "wrist_flex") and "+15.00 limited to +8.00" in step.detail


def test_wrong_action_shape_is_an_error_that_names_the_fix(fk):
    safety = SafetyFilter(fk=fk)
    with pytest.raises(ValueError, match=r"shape \(6,\).*chunk\[i\]"):
        safety.filter(np.zeros((10, 6)), HOME_POSE, 0.0)


def test_config_with_a_value_missing_is_refused():
    with pytest.raises(ValueError, match="max_step needs one value per joint"):
        SafetyConfig(max_step=(8.0,) * 5)


# ----- forward kinematics and workspace ------------------------------------------------------
def test_fk_matches_the_simulator_and_is_fast(fk, sim):
    sim.reset(seed=0)
    home = fk.grasp_position(HOME_POSE)
    np.testing.assert_allclose(home, sim.grasp_position(), atol=1e-9)
    assert home[2] == pytest.approx(0.0837, abs=1e-4)  # "jaws 8 cm above the table"
    start = time.perf_counter()
    for _ in range(200):
        fk.grasp_position(IN_BIN)
    assert (time.perf_counter() - start) / 200 < 1e-3


def test_home_pose_is_accepted(fk):
    result = SafetyFilter(fk=fk).filter(HOME_POSE, HOME_POSE, 0.0)
    assert result.interventions == [] and np.array_equal(result.action, HOME_POSE)


def test_reaching_below_the_table_is_refused(fk):
    assert fk.grasp_position(UNDER_TABLE)[2] < -0.015
    safety = SafetyFilter(fk=fk)
    result = safety.filter(UNDER_TABLE, HOME_POSE, 0.0)
    assert "workspace" in kinds(result) and np.array_equal(result.action, HOME_POSE)
    assert "below the minimum height" in result.interventions[-1].detail
    assert safety.counts["workspace"] == 1


def test_reaching_down_into_the_bin_is_accepted(fk):
    grasp = fk.grasp_position(IN_BIN)
    floor, wall = box("bin_floor"), box("bin +x wall")
    assert floor.lower[0] < grasp[0] < floor.upper[0] and floor.lower[1] < grasp[1] < floor.upper[1]
    assert grasp[2] < wall.upper[2]  # below the top of the walls: inside the bin
    result = SafetyFilter(fk=fk).filter(IN_BIN, IN_BIN, 0.0)
    assert result.interventions == [] and np.array_equal(result.action, IN_BIN)


def test_a_pose_inside_a_bin_wall_is_refused(fk):
    assert box("bin +x wall").contains(fk.grasp_position(IN_BIN_WALL), margin=0.0)
    result = SafetyFilter(fk=fk).filter(IN_BIN_WALL, IN_BIN, 0.0)
    assert "workspace" in kinds(result) and np.array_equal(result.action, IN_BIN)
    assert "inside the bin +x wall" in result.interventions[-1].detail


def test_a_jump_through_a_wall_is_refused_though_both_ends_are_safe(fk):
    """With a fast enough step the grasp point could hop over a 5 mm wall between two ticks."""
    safety = SafetyFilter(SafetyConfig(max_step=(90.0,) * 6), fk)
    assert safety.filter(OUTSIDE_BIN_WALL, OUTSIDE_BIN_WALL, 0.0).interventions == []
    result = safety.filter(IN_BIN, OUTSIDE_BIN_WALL, 1 / 30)
    assert kinds(result) == ["workspace"] and np.array_equal(result.action, OUTSIDE_BIN_WALL)
    assert "goes into the bin +x wall" in result.interventions[0].detail


@pytest.mark.parametrize("seed", [0, 1])
def test_the_expert_demonstrations_pass_untouched(fk, sim, seed):
    """The defaults must not get in the way of the task: no intervention on a whole pick and place."""
    sim.reset(seed=seed)
    expert = ScriptedExpert(sim, "red")
    safety = SafetyFilter(fk=fk)
    previous = sim.joint_positions()
    for tick in range(expert.n_planned_steps):
        action = expert.act()
        result = safety.filter(action, previous, tick / 30)
        assert result.interventions == [], result.interventions
        previous = result.action
    assert sum(safety.counts.values()) == 0


# ----- watchdog, e-stop, contact -------------------------------------------------------------
def test_watchdog_holds_after_the_timeout_and_not_before(fk):
    safety = SafetyFilter(fk=fk)
    timeout = safety.config.watchdog_timeout_s
    assert safety.watchdog(100.0) is None  # nothing commanded yet: nothing to hold
    safety.filter(HOME_POSE, HOME_POSE, 10.0)
    assert safety.watchdog(10.0 + timeout) is None
    held = safety.watchdog(10.0 + timeout + 1 / 30)
    assert kinds(held) == ["watchdog"] and np.array_equal(held.action, HOME_POSE)
    safety.filter(HOME_POSE, HOME_POSE, 11.0)  # a fresh action re-arms it
    assert safety.watchdog(11.0 + timeout / 2) is None
    assert safety.counts["watchdog"] == 1


def test_emergency_stop_holds_until_reset(fk):
    safety = SafetyFilter(fk=fk)
    safety.filter(HOME_POSE, HOME_POSE, 0.0)
    safety.emergency_stop("operator pressed stop")
    where_it_stopped = HOME_POSE + [1.0, 0, 0, 0, 0, 0]
    for tick, measured in enumerate([where_it_stopped, HOME_POSE - 3.0, HOME_POSE + 3.0]):
        result = safety.filter(HOME_POSE + 5.0, measured, (tick + 1) / 30)
        assert kinds(result) == ["estop"] and np.array_equal(result.action, where_it_stopped)
    assert "operator pressed stop" in result.interventions[0].detail
    safety.reset_emergency_stop()
    resumed = safety.filter(HOME_POSE + 5.0, HOME_POSE, 1.0)
    assert resumed.interventions == [] and np.array_equal(resumed.action, HOME_POSE + 5.0)
    assert safety.counts["estop"] == 3


def test_contact_force_above_the_limit_triggers_the_emergency_stop(fk):
    safety = SafetyFilter(fk=fk)
    assert not safety.check_contact(5.0, 0.0) and not safety.emergency_stopped
    assert safety.check_contact(40.0, 0.1) and safety.emergency_stopped
    assert kinds(safety.filter(HOME_POSE, HOME_POSE, 0.2)) == ["estop"]
    assert safety.check_contact(float("nan"), 0.3)  # a broken reading is not a safe one
    assert safety.counts["contact"] == 2 and "40.0 N exceeds 15 N" in safety.log[0].detail


def test_arm_contact_force_is_zero_at_home_and_large_pressing_into_the_table(sim):
    sim.reset(seed=0)
    assert arm_contact_force(sim) == pytest.approx(0.0, abs=1e-6)  # the cubes touch the table, the arm not
    sim.apply_action(UNDER_TABLE)
    sim.advance(0.5)  # the servos press the jaws onto the table at up to their stall torque
    assert arm_contact_force(sim) > SafetyConfig().max_contact_force_n


# ----- chunks --------------------------------------------------------------------------------
def _chunk(*values: float) -> np.ndarray:
    """A chunk whose i-th action has every joint at ``values[i]``: easy to follow by hand."""
    return np.repeat(np.array(values, dtype=float)[:, None], 6, axis=1)


def _overlapping_queue(aggregation: str) -> ChunkQueue:
    """Three chunks of four: A for steps 0-3, B for 2-5, C for 3-6."""
    queue = ChunkQueue(aggregation, ensemble_decay=math.log(2))  # weights 1, 1/2, 1/4 (oldest first)
    queue.add(_chunk(0, 1, 2, 3), start_step=0)
    queue.add(_chunk(10, 11, 12, 13), start_step=2)
    queue.add(_chunk(20, 21, 22, 23), start_step=3)
    return queue


@pytest.mark.parametrize(
    "aggregation, expected",
    [
        # step:       0  1  2       3                4     5     6
        ("latest", [0, 1, 10, 20, 21, 22, 23]),
        ("average", [0, 1, 6, 34 / 3, 16.5, 17.5, 23]),
        # (1*A + 1/2*B + 1/4*C) / (1 + 1/2 + 1/4) over the chunks covering each step
        ("ensemble", [0, 1, 14 / 3, 54 / 7, 15, 16, 23]),
    ],
)
def test_each_aggregation_on_overlapping_chunks(aggregation, expected):
    queue = _overlapping_queue(aggregation)
    for step, value in enumerate(expected):
        np.testing.assert_allclose(queue.pop(step), np.full(6, value), rtol=1e-12)
    assert queue.pop(len(expected)) is None


def test_ensemble_weights_favour_the_older_chunk():
    queue = ChunkQueue("ensemble", ensemble_decay=0.5)
    queue.add(_chunk(0.0), start_step=0)
    queue.add(_chunk(10.0), start_step=0)
    assert queue.pop(0)[0] == pytest.approx(10 * math.exp(-0.5) / (1 + math.exp(-0.5)))  # 3.78 < 5


def test_an_uncovered_step_gives_none():
    queue = ChunkQueue()
    assert queue.pop(0) is None and queue.remaining(0) == 0
    queue.add(_chunk(1, 2), start_step=1)
    queue.add(_chunk(5, 6), start_step=5)
    assert queue.remaining(1) == 2  # the gap at steps 3-4 ends the run of covered steps
    assert queue.pop(3) is None
    np.testing.assert_array_equal(queue.pop(5), np.full(6, 5.0))


def test_past_steps_are_dropped():
    queue = ChunkQueue("average")
    queue.add(_chunk(0, 1, 2, 3), start_step=0)
    np.testing.assert_array_equal(queue.pop(2), np.full(6, 2.0))  # steps 0-1 skipped (slow start)
    assert queue.remaining(3) == 1
    with pytest.raises(ValueError, match="not after the last popped step 2"):
        queue.pop(1)
    # A late chunk for the observation of step 0: only its action for step 3 is still of use.
    queue.add(_chunk(100, 100, 100, 7), start_step=0)
    np.testing.assert_array_equal(queue.pop(3), np.full(6, 5.0))  # mean of 3 and 7
    assert queue.remaining(4) == 0 and queue.pop(4) is None


def test_a_batched_chunk_is_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"shape \(K, 6\).*chunk\[0\]"):
        ChunkQueue().add(np.zeros((1, 10, 6)), start_step=0)


# ----- EMA -----------------------------------------------------------------------------------
def test_ema_with_alpha_one_is_the_identity():
    smoother = EmaSmoother(alpha=1.0)
    for action in np.random.default_rng(0).normal(size=(20, 6)):
        np.testing.assert_array_equal(smoother.smooth(action), action)


def test_ema_step_response_converges_with_the_documented_lag():
    smoother = EmaSmoother(alpha=0.3)
    smoother.smooth(np.zeros(6))
    outputs = [smoother.smooth(np.ones(6))[0] for _ in range(60)]
    np.testing.assert_allclose(outputs[:3], [0.3, 0.51, 0.657])  # 1 - 0.7**n
    assert outputs[-1] == pytest.approx(1.0, abs=1e-6)
    smoother.reset()
    np.testing.assert_array_equal(smoother.smooth(np.full(6, 4.0)), np.full(6, 4.0))


def test_ema_passes_nan_on_without_poisoning_later_outputs():
    smoother = EmaSmoother(alpha=0.5)
    smoother.smooth(np.zeros(6))
    assert np.isnan(smoother.smooth(np.full(6, np.nan))).all()
    np.testing.assert_array_equal(smoother.smooth(np.full(6, 2.0)), np.full(6, 1.0))


def test_ema_alpha_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\]"):
        EmaSmoother(alpha=0.0)
