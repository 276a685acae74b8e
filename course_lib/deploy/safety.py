"""The last check between a policy and the arm: every commanded action passes through ``SafetyFilter``.

A learned policy can output anything: NaN after a numerical blow-up, a joint far out of range, a
jump of 90 degrees between two ticks, a pose that drives the jaws into the table or through the
bin's wall. The filter turns each such action into one the arm may safely execute, and records
what it changed (an ``Intervention``), so a deployment report can say how often it had to step in.

The rules, applied in this order to each action:

1. **E-stop**: while an emergency stop is active, hold the pose the arm had when it stopped.
2. **NaN guard**: an action with NaN or inf anywhere is dropped whole (a partly valid vector is
   still a broken one) and the last command is held.
3. **Joint limits**: clip each joint into its range.
4. **Velocity**: move each joint at most ``max_step`` from the last command per control tick.
5. **Workspace**: if the grasp point would go below the table margin or into the bin's walls,
   hold the last safe command instead of moving towards it.

Two more checks run beside the actions: a **watchdog** that holds position when no fresh action
arrived for a while (a crashed inference server must not leave the arm running), and a
**contact-force** check (simulation only) that triggers the e-stop when the arm hits something hard.

Units are LeRobot's (see ``course_lib.sim.units``): degrees for the five body joints, 0-100 for
the gripper, in the order of ``MOTOR_NAMES``; the control loop runs at 30 Hz.

The rules are here, plain numpy; the geometry and physics they consult (keep-out boxes, forward
kinematics of the grasp point, the simulator's contact force) are in :mod:`course_lib.deploy.workspace`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from course_lib.deploy.workspace import (
    N_JOINTS, ForwardKinematics, KeepOutBox, as_joint_vector, scene_keep_out_boxes,
)
from course_lib.sim.units import CLIP_TOLERANCE, LOWER_LIMITS, MOTOR_NAMES, UPPER_LIMITS

INTERVENTION_KINDS: tuple[str, ...] = (
    "nan", "joint_limit", "velocity", "workspace", "watchdog", "estop", "contact"
)


@dataclass(frozen=True)
class Intervention:
    """One time the filter changed or refused a command, and why."""

    kind: str  # one of INTERVENTION_KINDS
    joint: str | None  # the joint concerned, or None when the whole action was affected
    detail: str  # human-readable, with the numbers involved
    time_s: float  # the control loop's clock when it happened


@dataclass
class SafeAction:
    """What may be commanded this tick, and the interventions that shaped it (empty: untouched)."""

    action: np.ndarray
    interventions: list[Intervention] = field(default_factory=list)


# ----- configuration -------------------------------------------------------------------------
@dataclass(frozen=True)
class SafetyConfig:
    """The limits the filter enforces. Per-joint values are in ``MOTOR_NAMES`` order, LeRobot units."""

    # The arm's calibrated ranges (course_lib.sim.units.JOINT_LIMITS): the firmware clips there
    # anyway, clipping here first makes every clip visible in the log.
    lower_limits: tuple[float, ...] = tuple(LOWER_LIMITS.tolist())
    upper_limits: tuple[float, ...] = tuple(UPPER_LIMITS.tolist())
    # Largest change per 1/30 s tick: 8 degrees (240 deg/s) for the body joints, 10 units for the
    # gripper (fully open to closed in 0.33 s). The scripted expert's demonstrations move at most
    # 5.3 deg and 6.1 gripper units per tick, so normal motion passes untouched, while a policy's
    # glitch cannot fling the arm across the table in one tick.
    max_step: tuple[float, ...] = (8.0, 8.0, 8.0, 8.0, 8.0, 10.0)
    # The jaw tips reach 1 cm past the grasp point: with the gripper pointing down, a grasp point
    # lower than this drives the tips into the table. The expert's grasp point stops at 1.05 cm.
    min_grasp_height_m: float = 0.01
    # The bin's walls and floor, from the scene. On a real rig, measure the bin and list it here.
    keep_out_boxes: tuple[KeepOutBox, ...] = field(default_factory=scene_keep_out_boxes)
    # The grasp point is a single point, but the jaws and a held cube (1.25 cm half-size) surround
    # it: keep it this far from every keep-out box. 1 cm still leaves a 7 cm square of the bin's
    # 9 cm inside to release into, and the expert's carry height (8 cm) clears the grown walls.
    keep_out_margin_m: float = 0.01
    # Six ticks without a fresh action: long enough to ride out a slow loop iteration or a garbage
    # collection pause, short enough that a dead inference server stops the arm within 0.2 s.
    watchdog_timeout_s: float = 0.2
    # Newtons, simulation only. The expert's opening jaws push on the bin wall with up to 8 N;
    # the arm pressing into the table with its servos at stall torque pushes with about 25 N.
    max_contact_force_n: float = 15.0

    def __post_init__(self) -> None:
        """Refuse a config that cannot be enforced, naming the field at fault."""
        for name in ("lower_limits", "upper_limits", "max_step"):
            values = getattr(self, name)
            if len(values) != N_JOINTS:
                raise ValueError(f"SafetyConfig.{name} needs one value per joint {list(MOTOR_NAMES)}, got {values}")
        if not np.all(np.array(self.lower_limits) < np.array(self.upper_limits)):
            raise ValueError(
                f"SafetyConfig: every lower limit must be below its upper limit, got "
                f"{self.lower_limits} and {self.upper_limits}"
            )
        if not np.all(np.array(self.max_step) > 0):
            raise ValueError(f"SafetyConfig.max_step must be positive for every joint, got {self.max_step}")
        if self.watchdog_timeout_s <= 0:
            raise ValueError(f"SafetyConfig.watchdog_timeout_s must be positive, got {self.watchdog_timeout_s}")


# ----- the filter ----------------------------------------------------------------------------
class SafetyFilter:
    """Applies ``SafetyConfig`` to every action and keeps count of each kind of intervention.

    Call ``filter`` with each action the policy produces, ``watchdog`` once per control tick, and
    (in simulation) ``check_contact`` with :func:`~course_lib.deploy.workspace.arm_contact_force`.
    Everything it does is plain, deterministic numpy, except the forward kinematics of the workspace check.
    """

    def __init__(self, config: SafetyConfig | None = None, fk: ForwardKinematics | None = None) -> None:
        self.config = SafetyConfig() if config is None else config
        self._fk = ForwardKinematics() if fk is None else fk
        self._lower = np.array(self.config.lower_limits)
        self._upper = np.array(self.config.upper_limits)
        self._max_step = np.array(self.config.max_step)
        self.counts: dict[str, int] = {kind: 0 for kind in INTERVENTION_KINDS}
        self.log: list[Intervention] = []
        self._last_command: np.ndarray | None = None  # what the arm was last told to do
        self._last_grasp: np.ndarray | None = None  # where that puts the grasp point
        self._last_action_s: float | None = None  # when the last fresh action arrived
        self._estop_reason: str | None = None
        self._estop_hold: np.ndarray | None = None

    @property
    def emergency_stopped(self) -> bool:
        return self._estop_reason is not None

    # ----- the action path ------------------------------------------------------------------
    def filter(self, action: np.ndarray, current_joints: np.ndarray, now_s: float) -> SafeAction:
        """The command to send for ``action``, given the measured ``current_joints``, at time ``now_s``."""
        action = as_joint_vector(action, "action")
        current = as_joint_vector(current_joints, "current_joints")
        if not np.all(np.isfinite(current)):
            raise ValueError(
                f"current_joints contains NaN or inf ({current.tolist()}): the joint reading failed; "
                f"fix the robot's sensor read before commanding the arm"
            )
        self._last_action_s = now_s
        if self._last_command is None:
            self._remember(current)  # the first step is limited relative to where the arm is
        if self.emergency_stopped:
            return self._hold_for_estop(current, now_s)
        if not np.all(np.isfinite(action)):
            return self._command(self._last_command, [self._nan_intervention(action, now_s)])
        clipped, clip_notes = self._clip_to_limits(action, now_s)
        step, step_notes = self._limit_step(clipped, now_s)
        workspace_notes = self._check_workspace(clipped, step, now_s)
        command = self._last_command if workspace_notes else step
        return self._command(command, clip_notes + step_notes + workspace_notes)

    def _nan_intervention(self, action: np.ndarray, now_s: float) -> Intervention:
        bad = [name for name, value in zip(MOTOR_NAMES, action) if not np.isfinite(value)]
        detail = f"non-finite values for {bad} in {action.tolist()}: holding the last command"
        return Intervention("nan", None, detail, now_s)

    def _clip_to_limits(self, action: np.ndarray, now_s: float) -> tuple[np.ndarray, list[Intervention]]:
        clipped = np.clip(action, self._lower, self._upper)
        notes = [
            Intervention(
                "joint_limit",
                MOTOR_NAMES[j],
                f"{MOTOR_NAMES[j]}: {action[j]:.2f} clipped to {clipped[j]:.2f} "
                f"(range {self._lower[j]:g} to {self._upper[j]:g})",
                now_s,
            )
            for j in np.flatnonzero(np.abs(clipped - action) > CLIP_TOLERANCE)
        ]
        return clipped, notes

    def _limit_step(self, target: np.ndarray, now_s: float) -> tuple[np.ndarray, list[Intervention]]:
        wanted = target - self._last_command
        allowed = np.clip(wanted, -self._max_step, self._max_step)
        notes = [
            Intervention(
                "velocity",
                MOTOR_NAMES[j],
                f"{MOTOR_NAMES[j]}: a step of {wanted[j]:+.2f} limited to {allowed[j]:+.2f} "
                f"(at most {self._max_step[j]:g} per tick)",
                now_s,
            )
            for j in np.flatnonzero(np.abs(allowed - wanted) > CLIP_TOLERANCE)
        ]
        return self._last_command + allowed, notes

    def _check_workspace(self, target: np.ndarray, step: np.ndarray, now_s: float) -> list[Intervention]:
        """Refuse the move if either the target or this tick's step leaves the safe workspace.

        The target is checked so the arm does not even start towards a pose under the table.
        The step is checked too, because that is what the arm executes this tick, and a safe
        target may still lie beyond a wall; its path (the straight line between grasp points, a
        good approximation for one small step) must not cross a wall, which a fast step could
        otherwise jump over between two ticks.
        """
        target_grasp = self._fk.grasp_position(target)
        step_grasp = target_grasp if np.array_equal(step, target) else self._fk.grasp_position(step)
        problem = self._point_problem("target", target_grasp)
        problem = problem or self._path_problem(self._last_grasp, step_grasp)
        if problem is None:
            return []
        return [Intervention("workspace", None, f"{problem}: holding the last safe command", now_s)]

    def _point_problem(self, label: str, grasp: np.ndarray) -> str | None:
        if grasp[2] < self.config.min_grasp_height_m:
            return (
                f"{label} grasp point {_fmt(grasp)} m is below the minimum height of "
                f"{self.config.min_grasp_height_m:g} m above the table"
            )
        margin = self.config.keep_out_margin_m
        for box in self.config.keep_out_boxes:
            if box.contains(grasp, margin):
                return f"{label} grasp point {_fmt(grasp)} m is inside the {box.name} (grown by {margin:g} m)"
        return None

    def _path_problem(self, start: np.ndarray, end: np.ndarray) -> str | None:
        """Why moving the grasp point from ``start`` to ``end`` is unsafe, or None.

        A box that already contains ``start`` is skipped, so an arm that finds itself inside one
        (placed there by hand, say) is allowed to move out instead of being frozen there.
        """
        if end[2] < self.config.min_grasp_height_m:
            return self._point_problem("next step's", end)
        margin = self.config.keep_out_margin_m
        for box in self.config.keep_out_boxes:
            if not box.contains(start, margin) and box.segment_touches(start, end, margin):
                return (
                    f"the move from {_fmt(start)} to {_fmt(end)} m goes into the {box.name} "
                    f"(grown by {margin:g} m)"
                )
        return None

    def _command(self, command: np.ndarray, interventions: list[Intervention]) -> SafeAction:
        """Record ``interventions``, remember ``command`` as the last one sent, and return both."""
        self._record(interventions)
        self._remember(command)
        return SafeAction(command.copy(), interventions)

    def _record(self, interventions: list[Intervention]) -> None:
        for intervention in interventions:
            self.counts[intervention.kind] += 1
            self.log.append(intervention)

    def _remember(self, command: np.ndarray) -> None:
        self._last_command = command.copy()
        self._last_grasp = self._fk.grasp_position(command)

    # ----- watchdog, emergency stop, contact ------------------------------------------------
    def watchdog(self, now_s: float) -> SafeAction | None:
        """Call once per control tick: a hold command if no fresh action came for too long, else None.

        The hold is the last command: it lies within one ``max_step`` of the one before, so the
        arm stops about where it was. Before the first action there is nothing to hold (the arm
        sits where it is), so the watchdog only starts counting from the first ``filter`` call.
        """
        if self._last_action_s is None:
            return None
        silence = now_s - self._last_action_s
        if silence <= self.config.watchdog_timeout_s:
            return None
        detail = (
            f"no fresh action for {silence:.3f} s (timeout {self.config.watchdog_timeout_s:g} s): "
            f"holding the last command"
        )
        return self._command(self._last_command, [Intervention("watchdog", None, detail, now_s)])

    def emergency_stop(self, reason: str) -> None:
        """Stop: every later ``filter`` call holds position until ``reset_emergency_stop``."""
        self._estop_reason = reason

    def reset_emergency_stop(self) -> None:
        """Resume after an emergency stop; the next step is limited relative to the held pose."""
        self._estop_reason = None
        self._estop_hold = None

    def _hold_for_estop(self, current: np.ndarray, now_s: float) -> SafeAction:
        """Hold the joints measured at the first tick of the stop.

        The pose is latched, not re-read every tick: commanding the freshly measured joints each
        tick would leave the servos no error to push against, and the arm would sink under gravity
        a little more every tick. Measured joints rather than the last command also release the
        push of an arm that was stopped pressing against something.
        """
        if self._estop_hold is None:
            self._estop_hold = current.copy()
        detail = (
            f"emergency stop ({self._estop_reason}): holding {_fmt(self._estop_hold)}; "
            f"call reset_emergency_stop() once the cause is cleared"
        )
        return self._command(self._estop_hold, [Intervention("estop", None, detail, now_s)])

    def check_contact(self, force_n: float, now_s: float) -> bool:
        """Trigger the emergency stop if ``force_n`` exceeds the limit (a NaN reading does too).

        Returns whether it triggered. Feed it ``arm_contact_force(sim)`` every tick in simulation.
        """
        limit = self.config.max_contact_force_n
        if force_n <= limit:
            return False
        detail = f"arm contact force {force_n:.1f} N exceeds {limit:g} N: emergency stop"
        self._record([Intervention("contact", None, detail, now_s)])
        self.emergency_stop(f"contact force {force_n:.1f} N")
        return True


# ----- helpers -------------------------------------------------------------------------------
def _fmt(vector: np.ndarray) -> str:
    return "(" + ", ".join(f"{value:.3f}" for value in vector) + ")"
