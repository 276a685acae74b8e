"""The rig's two arms, as the shafts of their servos: what each encoder reads, what each motor drives.

The simulated servo bus (``course_lib.sim.feetech``) turns LeRobot's register reads and writes
into two calls on a *shaft*: ``angle_deg()`` (the encoder) and ``drive(goal_deg)`` (torque on,
towards a goal) or ``drive(None)`` (torque off). This module answers both from the simulation.

A shaft angle is the joint angle in degrees, zero in the middle of the joint's range; the
gripper's is the jaw opening, 0 to 90 degrees. Only the gripper differs from LeRobot units
(0 to 100), so :func:`to_shaft_deg` and :func:`to_lerobot` convert at the edges.

A joint whose torque is off is *held by a hand*: it stays where it is, or moves towards a target
the hand was given, at the hand's speed. An arm the hand has moved is :attr:`Arm.in_hand` until its
motors drive it again: someone is at it (calibrating it, most likely), and the scripted expert
leaves its scene alone meanwhile. The follower's hand is kinematic (its angle is written
at every physics step, velocity zero) rather than a weak actuator, because calibration records
each joint's extremes: an actuator fighting gravity would stop short, differently at each end.

Every method here expects the rig's lock held, except the shafts', which the bus thread calls:
they take the lock themselves.
"""

from __future__ import annotations

import threading

import numpy as np

from course_lib.sim.rig.settings import ARMS
from course_lib.sim.scene import HOME_POSE, SO100Sim
from course_lib.sim.units import JOINT_LIMITS, LOWER_LIMITS, MOTOR_NAMES, UPPER_LIMITS, lerobot_to_sim, sim_to_lerobot

ENCODER_STEPS = 4096  # an STS3215 counts 4096 steps per turn


def to_shaft_deg(lerobot_values: np.ndarray) -> np.ndarray:
    """LeRobot units (degrees, gripper 0-100) to shaft angles in degrees (gripper 0-90)."""
    return np.rad2deg(lerobot_to_sim(lerobot_values))


def to_lerobot(shaft_deg: np.ndarray) -> np.ndarray:
    """Shaft angles in degrees to LeRobot units."""
    return sim_to_lerobot(np.deg2rad(shaft_deg))


SHAFT_LOWER_DEG = to_shaft_deg(LOWER_LIMITS)
SHAFT_UPPER_DEG = to_shaft_deg(UPPER_LIMITS)


def mount_offsets(seed: int, arm: str) -> list[int]:
    """Encoder reading of each motor with its joint in the middle, as assembled.

    On a real arm it depends on how each horn was pressed onto its shaft, so it differs from motor
    to motor and between the two arms; calibration exists to measure it. The rig draws it from a
    seed so that the same seed always builds the same arms. The last tick, 4095, is left out: a
    motor reading it mid-range needs a homing offset of 2048, one more than the register holds, and
    LeRobot's half-turn homing then fails (a 1-in-4096 bad luck on a real arm).
    """
    rng = np.random.default_rng([seed, ARMS.index(arm)])
    return rng.integers(0, ENCODER_STEPS - 1, size=len(MOTOR_NAMES)).tolist()


def move_toward(current: np.ndarray, target: np.ndarray, max_step: np.ndarray) -> np.ndarray:
    """Step each value towards its target by at most ``max_step``, landing on it exactly."""
    return current + np.clip(target - current, -max_step, max_step)


class JointShaft:
    """One motor's shaft, as the servo bus sees it (the ``Shaft`` protocol of ``course_lib.sim.feetech``)."""

    def __init__(self, arm: Arm, index: int):
        self.arm = arm
        self.index = index

    def angle_deg(self) -> float:
        with self.arm.lock:
            return float(self.arm.angles_deg()[self.index])

    def drive(self, goal_deg: float | None) -> None:
        with self.arm.lock:
            self.arm.drive(self.index, goal_deg)


class Arm:
    """What both arms share: six joints, each driven by its motor (torque on) or held by a hand."""

    def __init__(self, name: str, lock: threading.Lock, hand_speed_deg_s: float):
        self.name = name
        self.lock = lock
        self.default_hand_speed = hand_speed_deg_s
        self.torque_on = np.zeros(len(MOTOR_NAMES), dtype=bool)
        self.goal_deg = self.angles_deg()
        self.hand_target_deg = self.angles_deg()
        self.hand_speed = np.full(len(MOTOR_NAMES), hand_speed_deg_s)
        self.in_hand = False  # the hand moved it since its motors last drove it
        self.shafts = [JointShaft(self, index) for index in range(len(MOTOR_NAMES))]

    def angles_deg(self) -> np.ndarray:
        """The six shaft angles now."""
        raise NotImplementedError

    def drive(self, index: int, goal_deg: float | None) -> None:
        """Torque on towards ``goal_deg`` (clipped to the joint's range), or off (``None``)."""
        if goal_deg is None:
            if self.torque_on[index]:
                self.torque_on[index] = False
                self.hand_target_deg[index] = self.angles_deg()[index]  # the hand takes it where it is
            return
        self.torque_on[index] = True
        self.in_hand = False
        self.goal_deg[index] = np.clip(goal_deg, SHAFT_LOWER_DEG[index], SHAFT_UPPER_DEG[index])

    def truth(self) -> dict[str, float]:
        """The joints' true values in LeRobot units: what a perfectly calibrated arm would report."""
        return dict(zip(MOTOR_NAMES, to_lerobot(self.angles_deg()).tolist()))

    def move_by_hand(self, targets: dict[str, float], speed_deg_s: float | None = None) -> None:
        """Send the hand towards ``targets`` (LeRobot units); only joints whose torque is off yield."""
        indices = [self._index(motor) for motor in targets]
        for motor, value in targets.items():
            low, high = JOINT_LIMITS[motor]
            if not low <= value <= high:
                raise ValueError(f"{self.name} {motor}={value} is outside its range [{low}, {high}]")
        driven = [MOTOR_NAMES[i] for i in indices if self.torque_on[i]]
        if driven:
            raise ValueError(
                f"{self.name} {', '.join(driven)}: torque is on, the motor holds the joint against the hand. "
                f"Disable torque first (bus.disable_torque(), or disconnect LeRobot)"
            )
        pose = to_lerobot(self.hand_target_deg)
        pose[indices] = [targets[MOTOR_NAMES[i]] for i in indices]
        self.hand_target_deg[indices] = to_shaft_deg(pose)[indices]
        self.hand_speed[indices] = speed_deg_s or self.default_hand_speed
        self.in_hand = True

    def _index(self, motor: str) -> int:
        if motor not in MOTOR_NAMES:
            raise ValueError(f"unknown motor {motor!r}; motors: {', '.join(MOTOR_NAMES)}")
        return MOTOR_NAMES.index(motor)


class FollowerArm(Arm):
    """The arm in the simulated scene: motors are MuJoCo position actuators, the hand is kinematic."""

    def __init__(self, sim: SO100Sim, lock: threading.Lock, hand_speed_deg_s: float):
        self.sim = sim
        model = sim.model
        self._qpos = np.array([model.joint(motor).qposadr[0] for motor in MOTOR_NAMES])
        self._dofs = np.array([model.joint(motor).dofadr[0] for motor in MOTOR_NAMES])
        super().__init__("follower", lock, hand_speed_deg_s)
        self.held_deg = self.angles_deg()
        self.elapsed_s = 0.0  # simulated time lived through; unlike MjData.time, a new scene does not reset it

    def angles_deg(self) -> np.ndarray:
        return np.rad2deg(self.sim.data.qpos[self._qpos])

    def drive(self, index: int, goal_deg: float | None) -> None:
        super().drive(index, goal_deg)
        if goal_deg is None:
            self.held_deg[index] = self.angles_deg()[index]
        else:
            self.sim.data.ctrl[index] = np.deg2rad(self.goal_deg[index])  # actuators are in MOTOR_NAMES order

    def advance(self, n_steps: int) -> None:
        """Run ``n_steps`` physics steps, with the hand holding (and moving) the joints whose torque is off."""
        self.elapsed_s += n_steps * self.sim.model.opt.timestep
        held = ~self.torque_on
        if not held.any():
            self.sim.step(n_steps)
            return
        max_step = self.hand_speed * self.sim.model.opt.timestep
        for _ in range(n_steps):
            self.held_deg = move_toward(self.held_deg, self.hand_target_deg, max_step)
            self.sim.step()
            held_rad = np.deg2rad(self.held_deg[held])
            self.sim.data.qpos[self._qpos[held]] = held_rad
            self.sim.data.qvel[self._dofs[held]] = 0.0
            self.sim.data.ctrl[held] = held_rad  # the idle actuator adds no force of its own

    def after_scene_reset(self) -> None:
        """``SO100Sim.reset`` put the arm at home: motors and hand now hold it there."""
        self.goal_deg = self.angles_deg()
        self.hand_target_deg = self.angles_deg()
        self.held_deg = self.angles_deg()
        self.sim.data.ctrl[:] = np.deg2rad(self.goal_deg)


class LeaderArm(Arm):
    """The arm a person (or the scripted expert) moves: light, so it has no physics at all."""

    def __init__(self, lock: threading.Lock, hand_speed_deg_s: float):
        self._angles_deg = to_shaft_deg(HOME_POSE)
        super().__init__("leader", lock, hand_speed_deg_s)

    def angles_deg(self) -> np.ndarray:
        return self._angles_deg.copy()

    def advance(self, seconds: float) -> None:
        """Joints move at hand speed: towards the goal if torque is on, else towards the hand's target."""
        target = np.where(self.torque_on, self.goal_deg, self.hand_target_deg)
        self._angles_deg = move_toward(self._angles_deg, target, self.hand_speed * seconds)

    def place(self, lerobot_pose: np.ndarray) -> None:
        """Put the joints whose torque is off at ``lerobot_pose`` at once: the expert's hand."""
        free = ~self.torque_on
        pose = to_shaft_deg(lerobot_pose)
        self._angles_deg[free] = pose[free]
        self.hand_target_deg[free] = pose[free]
