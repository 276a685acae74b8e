"""Why did an episode fail? Read off the simulator's ground truth, step by step.

A success rate says how often a policy fails, not what to fix. The simulator knows what a camera
cannot: where the grasp point was, how wide the jaws were, where the cube was and how tilted.
``course_lib.rollout`` records one :class:`GroundTruth` per control step; :func:`classify_failure`
turns that trace into one of :data:`FAILURE_MODES` and the step where it happened. It is a pure
function (no simulator), so each mode is tested on hand-made traces.

The modes are checked in the order of :data:`FAILURE_MODES`'s first six entries, and the first that
applies wins: a wrong cube explains everything after it, a cube never reached explains a gripper
closing in the air, and so on.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

FAILURE_MODES: tuple[str, ...] = (
    "wrong_cube",  # another cube than the named one was lifted, or ended in the bin
    "never_reached",  # the grasp point never came over the target cube
    "closed_too_early",  # the jaws first closed away from a grasp, and the cube never left the table
    "edge_grasp",  # the cube was lifted, but tilted in the jaws or slipped out at once
    "dropped",  # the cube was lifted and held, then let go of outside the bin
    "timeout",  # none of the above: e.g. held the cube but never placed it, or grasped it but never lifted
    "safety_stop",  # reserved for deployments (a safety layer stopped the arm); simulated rollouts never give it
)
"""Every way an episode can fail, in the order :func:`classify_failure` checks them."""

REACH_XY = 0.03
"""Metres, grasp point to cube centre across the table: "over the cube" is within about a cube's
width (2.5 cm) plus a little, so a grasp point this close is aiming at this cube and no other (cubes
lie at least 7 cm apart)."""
REACH_HEIGHT = 0.06
"""Metres of the grasp point above the cube's centre that still count as reaching it: the expert's
pre-grasp hover (4.75 cm) counts, the start pose (about 7 cm above every cube) does not."""
CLOSED_OPENING = 20.0
"""Gripper opening (LeRobot 0-100) below which the jaws count as closed. Pinching a 2.5 cm cube stops
them at about 17.5 and the start pose is 30, so crossing 20 means the jaws closed on something or nothing."""
GRASP_XY_TOLERANCE = 0.015
"""Metres across the table between grasp point and cube centre where closing the jaws can pinch the
cube: the expert closes within 0.5 cm; beyond 1.5 cm one jaw lands on the cube's top."""
GRASP_HEIGHT_TOLERANCE = 0.015
"""Metres of the grasp point above the cube's centre where closing can still pinch it: the expert
closes 0.7 cm above; 1.5 cm above, the jaw tips are level with the cube's top (it is 1.25 cm up)."""
LIFT_HEIGHT = 0.02
"""Metres a held cube must rise above where it started to count as lifted: more than a nudge or a tip-over
can raise it, well under the expert's 6.5 cm lift."""
EDGE_TILT = np.deg2rad(25.0)
"""Radians a lifted cube may lean away from face-up before it counts as held by an edge. The expert's
face-to-face pinch leans at most about 13 degrees; a pinch across two edges leans about 45."""
SLIP_STEPS = 10
"""Control steps (1/3 s) a first lift must last: a cube that falls out sooner slipped at once,
a sign of a poor grasp; the expert holds its cube lifted for over 2 s."""


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator knows after one control step (world frame, metres)."""

    grasp: np.ndarray
    """Position ``(3,)`` of the grasp point between the jaws."""
    gripper: float
    """Measured jaw opening, LeRobot units (0 closed, 100 open)."""
    target: np.ndarray
    """Centre ``(3,)`` of the cube the instruction names."""
    target_tilt: float
    """Radians between the target cube's nearest face normal and straight up (0 = lying flat)."""
    target_held: bool
    """Whether a jaw touches the target cube."""
    other_heights: tuple[float, ...] = ()
    """Centre heights of the other cubes on the table."""
    other_in_bin: bool = False
    """Whether another cube rests in the bin."""


class Failure(NamedTuple):
    mode: str
    """One of :data:`FAILURE_MODES`."""
    step: int
    """The control step (1 = the first) where it happened; the last step for ``never_reached`` and ``timeout``."""


def tilt(quaternion: np.ndarray) -> float:
    """Radians a cube with orientation ``(w, x, y, z)`` leans away from lying on a face.

    The third row of its rotation matrix is straight-up seen in the cube's own axes; the cube lies
    flat when one axis points straight up or down, i.e. when one entry of that row is ±1.
    """
    w, x, y, z = np.asarray(quaternion, dtype=float) / np.linalg.norm(quaternion)
    up_in_cube = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    return float(np.arccos(min(1.0, np.max(np.abs(up_in_cube)))))


class FirstClose(NamedTuple):
    """Where the grasp point was when the jaws first closed: the moment most camera-policy failures are decided."""

    step: int
    """The control step (1 = the first)."""
    distance: float
    """Metres across the table from the grasp point to the target cube's centre."""
    height: float
    """Metres of the grasp point above the target cube's centre."""

    @property
    def can_pinch(self) -> bool:
        """Whether closing there can pinch the cube (within ``GRASP_XY_TOLERANCE`` and ``GRASP_HEIGHT_TOLERANCE``)."""
        return self.distance <= GRASP_XY_TOLERANCE and self.height <= GRASP_HEIGHT_TOLERANCE


def first_close(trace: Sequence[GroundTruth]) -> FirstClose | None:
    """Where the jaws first closed (crossed ``CLOSED_OPENING``) in ``trace``, or ``None`` if they never did."""
    step = _first_step(np.array([state.gripper < CLOSED_OPENING for state in trace]))
    if step is None:
        return None
    state = trace[step - 1]
    return FirstClose(step, _horizontal_distance(state), _height_above_cube(state))


def classify_failure(trace: Sequence[GroundTruth], success: bool) -> Failure | None:
    """Why an episode with this per-step ``trace`` failed, or ``None`` if it succeeded."""
    if success:
        return None
    if not trace:
        raise ValueError("an episode's trace needs at least one step to classify its failure")
    last_step = len(trace)
    wrong = _first_step(_other_cube_taken(trace))
    if wrong:
        return Failure("wrong_cube", wrong)
    if not any(_over_cube(state) for state in trace):
        return Failure("never_reached", last_step)
    lifted = _lifted(trace)
    if not lifted.any():
        closed = first_close(trace)
        if closed and not closed.can_pinch:
            return Failure("closed_too_early", closed.step)
        return Failure("timeout", last_step)
    edge = _edge_grasp_step(trace, lifted)
    if edge:
        return Failure("edge_grasp", edge)
    if not trace[-1].target_held:
        return Failure("dropped", _last_index(lifted) + 2)  # the first step after the last lifted one
    return Failure("timeout", last_step)


def count_failures(modes: Sequence[str | None]) -> dict[str, int]:
    """How many episodes failed in each mode (``None``: a success), every mode listed, zeros included."""
    counts = Counter(mode for mode in modes if mode is not None)
    return {mode: counts[mode] for mode in FAILURE_MODES}


def _first_step(flags: np.ndarray) -> int | None:
    """The 1-based step of the first true flag, or ``None``."""
    return int(np.argmax(flags)) + 1 if flags.any() else None


def _last_index(flags: np.ndarray) -> int:
    return len(flags) - 1 - int(np.argmax(flags[::-1]))


def _horizontal_distance(state: GroundTruth) -> float:
    return float(np.hypot(*(state.grasp[:2] - state.target[:2])))


def _height_above_cube(state: GroundTruth) -> float:
    return float(state.grasp[2] - state.target[2])


def _over_cube(state: GroundTruth) -> bool:
    return _horizontal_distance(state) <= REACH_XY and _height_above_cube(state) <= REACH_HEIGHT


def _other_cube_taken(trace: Sequence[GroundTruth]) -> np.ndarray:
    """Per step: another cube is in the bin, or has risen ``LIFT_HEIGHT`` above where it started."""
    start = np.array(trace[0].other_heights)
    return np.array([state.other_in_bin or bool(np.any(np.array(state.other_heights) - start > LIFT_HEIGHT))
                     for state in trace])


def _lifted(trace: Sequence[GroundTruth]) -> np.ndarray:
    """Per step: the target cube is held and ``LIFT_HEIGHT`` above where it started (not merely knocked up)."""
    start = trace[0].target[2]
    return np.array([state.target_held and state.target[2] - start > LIFT_HEIGHT for state in trace])


def _edge_grasp_step(trace: Sequence[GroundTruth], lifted: np.ndarray) -> int | None:
    """The first lifted step with the cube tilted past ``EDGE_TILT``, or the step a first lift that
    lasted under ``SLIP_STEPS`` ended (before the episode did); else ``None``."""
    tilted = _first_step(lifted & np.array([state.target_tilt > EDGE_TILT for state in trace]))
    if tilted:
        return tilted
    start = int(np.argmax(lifted))
    run = int(np.argmin(lifted[start:])) if not lifted[start:].all() else len(lifted) - start
    slipped = start + run < len(lifted) and run < SLIP_STEPS
    return start + run + 1 if slipped else None
