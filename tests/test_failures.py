"""Failure modes from hand-made ground-truth traces: each mode, its step, and the order they are checked in."""

import numpy as np
import pytest

from course_lib.evaluate.failures import (
    EDGE_TILT,
    FAILURE_MODES,
    SLIP_STEPS,
    Failure,
    FirstClose,
    GroundTruth,
    classify_failure,
    count_failures,
    first_close,
    tilt,
)

CUBE = (0.15, 0.0, 0.0125)  # resting on the table
HOME = (0.10, 0.07, 0.083)  # the start pose's grasp point: 7 cm above the cube, 6 cm aside
HOVER = (0.15, 0.0, 0.06)  # over the cube, 4.75 cm above its centre
PINCH = (0.15, 0.0, 0.0155)  # where the expert closes


def at(grasp=HOME, gripper=40.0, cube=CUBE, tilt_deg=0.0, held=False, other=0.0125, other_in_bin=False):
    return GroundTruth(np.array(grasp), gripper, np.array(cube), np.deg2rad(tilt_deg), held, (other,), other_in_bin)


def carried(height: float, **kwargs) -> GroundTruth:
    """The cube held in closed jaws, its centre ``height`` above the table."""
    return at(grasp=(0.15, 0.0, height + 0.003), gripper=17.5, cube=(0.15, 0.0, height), held=True, **kwargs)


def test_a_success_has_no_failure_whatever_the_trace():
    assert classify_failure([at()], success=True) is None


def test_another_cube_lifted_or_in_the_bin_is_wrong_cube():
    lifting_the_other = [at(), at(other=0.02), at(other=0.05), carried(0.05)]
    assert classify_failure(lifting_the_other, False) == Failure("wrong_cube", 3)
    assert classify_failure([at(), at(), at(other_in_bin=True)], False) == Failure("wrong_cube", 3)


def test_a_grasp_point_never_over_the_cube_is_never_reached_even_if_the_jaws_close():
    aside = (0.15 + 0.031, 0.0, 0.02)  # low, but 3.1 cm to the side
    trace = [at(), at(grasp=aside), at(grasp=aside, gripper=0.0)]
    assert classify_failure(trace, False) == Failure("never_reached", 3)


def test_closing_over_but_high_above_the_cube_is_closed_too_early():
    trace = [at(), at(grasp=HOVER), at(grasp=HOVER, gripper=19.0), at(grasp=PINCH, gripper=0.0)]
    assert classify_failure(trace, False) == Failure("closed_too_early", 3)


def test_first_close_says_when_and_where_the_jaws_first_closed():
    trace = [at(), at(grasp=HOVER), at(grasp=HOVER, gripper=19.0), at(grasp=PINCH, gripper=0.0)]
    closed = first_close(trace)
    assert closed.step == 3 and closed.distance == pytest.approx(0.0) and closed.height == pytest.approx(0.0475)
    assert not closed.can_pinch
    assert first_close([at(), at(grasp=PINCH, gripper=17.5)]).can_pinch
    assert first_close([at(), at(grasp=HOVER)]) is None  # the jaws never closed


def test_the_first_close_plot_puts_each_closing_episode_on_both_panels():
    from types import SimpleNamespace

    from course_lib.evaluate import plot_first_close

    episodes = [SimpleNamespace(success=True, failure_mode=None, first_close=FirstClose(70, 0.004, 0.005)),
                SimpleNamespace(success=False, failure_mode="closed_too_early", first_close=FirstClose(62, 0.02, 0.02)),
                SimpleNamespace(success=False, failure_mode="never_reached", first_close=None)]
    fig = plot_first_close(episodes)
    heights = [collection.get_offsets()[:, 1].tolist() for collection in fig.axes[0].collections]
    assert heights == [[0.5], [2.0]]  # centimetres; the episode that never closed is left out
    assert [text.get_text() for text in fig.axes[1].get_legend().get_texts()] == ["success (1)", "closed too early (1)"]
    nothing_closed = plot_first_close(episodes[2:])
    assert "the jaws never closed" in nothing_closed.axes[0].texts[0].get_text()


def test_closing_where_the_cube_can_be_pinched_but_never_lifting_it_is_a_timeout():
    trace = [at(), at(grasp=PINCH), at(grasp=PINCH, gripper=17.5, held=True)]
    assert classify_failure(trace, False) == Failure("timeout", 3)


def test_a_lifted_cube_tilted_in_the_jaws_is_an_edge_grasp():
    leaning = np.rad2deg(EDGE_TILT) + 5
    trace = [at(), carried(0.0125), carried(0.04), carried(0.06, tilt_deg=leaning), carried(0.08, tilt_deg=leaning)]
    assert classify_failure(trace, False) == Failure("edge_grasp", 4)


def test_a_cube_that_slips_out_right_after_the_lift_is_an_edge_grasp():
    lift = [carried(0.05)] * (SLIP_STEPS - 1)
    trace = [at(), carried(0.0125), *lift, at(grasp=(0.15, 0.0, 0.05), gripper=10.0)]
    assert classify_failure(trace, False) == Failure("edge_grasp", len(trace))


def test_a_cube_held_up_long_enough_then_let_go_of_outside_the_bin_is_dropped():
    lift = [carried(0.08)] * SLIP_STEPS
    on_the_table = at(grasp=(0.15, 0.0, 0.08), gripper=40.0)
    trace = [at(), carried(0.0125), *lift, on_the_table, on_the_table]
    assert classify_failure(trace, False) == Failure("dropped", 2 + SLIP_STEPS + 1)


def test_a_cube_still_held_when_time_runs_out_is_a_timeout():
    trace = [at(), carried(0.0125), *[carried(0.08)] * (SLIP_STEPS + 2)]
    assert classify_failure(trace, False) == Failure("timeout", len(trace))


def test_an_empty_trace_is_refused():
    with pytest.raises(ValueError, match="at least one step"):
        classify_failure([], False)


def test_the_counts_list_every_mode_and_safety_stop_is_reserved():
    counts = count_failures([None, "dropped", "dropped", "timeout"])
    assert list(counts) == list(FAILURE_MODES) and "safety_stop" in counts
    assert counts["dropped"] == 2 and counts["timeout"] == 1 and sum(counts.values()) == 3


@pytest.mark.parametrize(("axis", "angle_deg", "expected_deg"),
                         [("x", 0, 0), ("x", 30, 30), ("y", 45, 45), ("x", 90, 0), ("z", 40, 0), ("x", 120, 30)])
def test_tilt_is_the_lean_away_from_the_nearest_face_down(axis, angle_deg, expected_deg):
    half = np.deg2rad(angle_deg) / 2
    vector = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[axis]
    quaternion = np.array([np.cos(half), *(np.sin(half) * np.array(vector))])
    assert np.rad2deg(tilt(quaternion)) == pytest.approx(expected_deg, abs=1e-6)
