"""The arms a control loop drives, and the clocks it keeps time by: what the loop needs from a robot, and three fits.

Why a module of its own: the control loop (:mod:`course_lib.deploy.robot_client`) knows a robot only
through :class:`RobotAdapter` (observe, command, success) and its :class:`Clock`; which arm stands behind
them, the simulated SO-100 or a LeRobot ``Robot``, and whether time is the wall clock's or the
simulation's, is this module's business, so a new arm means a new adapter here and no change to the loop.

* :class:`SimRobot`: the simulated SO-100 through its front camera, in real time (:class:`WallClock`) or
  as fast as the CPU allows (:class:`SimulatedClock`); it also reports its contact force
  (:class:`ContactSensing`), which the loop's contact e-stop reads.
* :class:`LeRobotRobot`: any connected LeRobot ``Robot`` with the SO-100's joint names.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from course_lib.deploy.workspace import arm_contact_force
from course_lib.sim.scene import SO100Sim
from course_lib.sim.units import FEATURE_NAMES

DEFAULT_FPS = 30

Observation = dict[str, np.ndarray]
"""What the server gets: ``{"state": (6,) float32, "front": (H, W, 3) uint8}``."""


# ── Clocks ──────────────────────────────────────────────────────────────────────────────────


class Clock(Protocol):
    """Where the loop reads the time and waits for its next tick."""

    def now(self) -> float:
        """Seconds, from any fixed origin."""

    def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline`` (at once if it has passed)."""


class WallClock:
    """Real time, for a real arm or a simulation paced like one."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        time.sleep(max(0.0, deadline - time.monotonic()))


class SimulatedClock:
    """The simulation's own time: each tick's physics step moves it on, so waiting costs nothing.

    The loop then runs as fast as the CPU allows, and every time it measures (watchdog timeouts,
    rates) is simulated time. The model still computes in wall time, so a simulation that runs
    faster than real time sees the model as slower than it is.
    """

    def __init__(self, sim: SO100Sim):
        self.sim = sim

    def now(self) -> float:
        return self.sim.time

    def sleep_until(self, deadline: float) -> None:
        pass


# ── Robots ──────────────────────────────────────────────────────────────────────────────────


class RobotAdapter(Protocol):
    """What the control loop needs from an arm, simulated or real."""

    clock: Clock

    def observe(self) -> tuple[Observation, np.ndarray]:
        """The observation for the server, and the measured joints (6, LeRobot units) for the safety filter."""

    def command(self, action: np.ndarray) -> None:
        """Send one joint target (6, LeRobot units); a simulation also advances by one tick here."""

    def success(self) -> bool | None:
        """Whether the task is done, or ``None`` where only a person can tell (a real arm)."""


class ContactSensing(Protocol):
    """A robot that can also tell how hard it presses on its surroundings (the simulator can, an SO-100 not)."""

    def contact_force(self) -> float:
        """The largest force (N) the arm exerts on the table or the bin right now."""


class SimRobot:
    """The simulated SO-100, observed through the front camera and advanced by ``1/fps`` per command.

    ``real_time=True`` paces the loop by the wall clock, like a real arm; ``real_time=False`` runs
    it as fast as the CPU allows, in simulated time (:class:`SimulatedClock`): fast, repeatable
    tests. ``fps`` must be the control loop's.
    """

    def __init__(self, seed: int = 0, cube_color: str = "red", image_size: tuple[int, int] = (96, 128),
                 real_time: bool = True, fps: int = DEFAULT_FPS):
        self.sim = SO100Sim()
        self.sim.reset(seed=seed, cube_color=cube_color)
        self.cube_color, self.image_size, self.fps = cube_color, image_size, fps
        self.clock: Clock = WallClock() if real_time else SimulatedClock(self.sim)

    def observe(self) -> tuple[Observation, np.ndarray]:
        joints = self.sim.joint_positions()
        frame = self.sim.render("front", *self.image_size)
        return {"state": joints.astype(np.float32), "front": frame}, joints

    def command(self, action: np.ndarray) -> None:
        self.sim.apply_action(action)
        self.sim.advance(1.0 / self.fps)

    def success(self) -> bool:
        return self.sim.is_success(self.cube_color)

    def contact_force(self) -> float:
        """The arm's largest contact force on the table or the bin (N): the control loop's contact e-stop reads it."""
        return arm_contact_force(self.sim)

    def close(self) -> None:
        self.sim.close()


class LeRobotRobot:
    """A LeRobot ``Robot`` (e.g. a connected ``so100_follower``) behind the control loop.

    Reads ``get_observation()`` (``"shoulder_pan.pos"``… and one frame per camera) and writes
    ``send_action()`` with the same joint names. Connect the robot before, disconnect it after.
    """

    def __init__(self, robot: Any, camera: str = "front"):
        missing = [name for name in FEATURE_NAMES if name not in robot.action_features]
        if missing:
            raise ValueError(f"the robot's actions lack {missing}: the control loop drives an SO-100/101 "
                             f"arm, whose actions are {FEATURE_NAMES}")
        self.robot, self.camera = robot, camera
        self.clock: Clock = WallClock()

    def observe(self) -> tuple[Observation, np.ndarray]:
        reading = self.robot.get_observation()
        if self.camera not in reading:
            cameras = [key for key in reading if key not in FEATURE_NAMES]
            raise ValueError(f"the robot has no camera {self.camera!r} (it has {cameras}): pass "
                             f"LeRobotRobot(robot, camera=NAME) with the camera the policy was trained on")
        joints = np.array([reading[name] for name in FEATURE_NAMES], dtype=np.float64)
        return {"state": joints.astype(np.float32), "front": np.asarray(reading[self.camera])}, joints

    def command(self, action: np.ndarray) -> None:
        self.robot.send_action({name: float(value) for name, value in zip(FEATURE_NAMES, action)})

    def success(self) -> None:
        return None
