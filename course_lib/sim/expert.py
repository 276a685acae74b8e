"""A scripted pick-and-place expert: the source of demonstrations for the course.

It cheats on purpose: it reads the cube's exact pose from the simulator, plans a top-down grasp
and replays a smooth joint trajectory. A learned policy has to do the same from camera images.

The plan is a list of segments. The first one moves in joint space from wherever the arm is to a
point above the cube; every later one moves the grasp point along a path in space (descend, lift,
swing over to the bin, lower, retreat), solved with damped-least-squares inverse kinematics at
every control step. Each segment follows a minimum-jerk time profile, so commands start and stop
smoothly.
"""

from dataclasses import dataclass

import mujoco
import numpy as np

from course_lib.sim.scene import CUBE_HALF_SIZE, SO100Sim, check_color
from course_lib.sim.units import GRIPPER_INDEX, MOTOR_NAMES, lerobot_to_sim, sim_to_lerobot

ARM_JOINTS = MOTOR_NAMES[:GRIPPER_INDEX]  # the five joints that place the gripper

# Heights of the grasp point above the table (metres).
# The grasp point goes 2 mm below the cube centre (1.05 cm above the table): the jaw tips reach
# 1 cm past it, so they stop just above the table, and the safety layer's 1 cm floor is kept.
# Aiming low leaves room above: a learnt policy that closes 1.5 cm or more above the centre pinches
# nothing, while one that aims low is stopped by the table and still pinches. Measured in notebook 04:
# with the same training, 167 of 200 scenes against 151 for an expert grasping 3 mm above the centre.
GRASP_HEIGHT = CUBE_HALF_SIZE - 0.002
PREGRASP_HEIGHT = 0.06
CARRY_HEIGHT = 0.08  # the held cube clears the bin's 4.5 cm walls by 2 cm
RELEASE_HEIGHT_ABOVE_FLOOR = CUBE_HALF_SIZE + 0.004  # low, so the cube barely drops

# The jaws are asymmetric: the fixed jaw's face sits exactly where the cube's face will be once
# pinched. Approaching with the cube shifted towards the moving jaw leaves the fixed jaw a gap to
# come down into; closing then slides the cube against it.
APPROACH_OFFSET_TOWARD_MOVING_JAW = 0.008

GRIPPER_OPEN = 40.0  # LeRobot 0-100 units: wide enough for a 2.5 cm cube with 2 cm to spare
GRIPPER_CLOSED = 0.0  # command fully closed; the cube stops the jaw and the servo squeezes


@dataclass(frozen=True)
class Waypoint:
    """Where the grasp point should be at the end of a segment, and how long to take."""

    position: np.ndarray  # world xyz of the grasp point
    jaw_yaw: float  # world heading of the jaw-opening direction, radians
    gripper: float  # LeRobot 0-100
    duration: float  # seconds


def min_jerk(fraction: np.ndarray) -> np.ndarray:
    """Minimum-jerk progress 0 -> 1: zero velocity and acceleration at both ends."""
    t = np.clip(fraction, 0.0, 1.0)
    return t**3 * (10 - 15 * t + 6 * t**2)


def top_down_rotation(jaw_yaw: float) -> np.ndarray:
    """Gripper frame whose tool axis (x) points down and whose jaws open along ``jaw_yaw``."""
    tool_axis = np.array([0.0, 0.0, -1.0])
    jaw_axis = np.array([np.cos(jaw_yaw), np.sin(jaw_yaw), 0.0])
    return np.column_stack([tool_axis, jaw_axis, np.cross(tool_axis, jaw_axis)])


class ArmIK:
    """Damped-least-squares inverse kinematics for the grasp site, on a scratch copy of the state."""

    ORIENTATION_WEIGHT = 0.1  # metres of position error worth one radian of orientation error
    DAMPING = 1e-3
    TOLERANCE = 1e-5

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site("grasp").id
        self.qpos_ids = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dof_ids = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.lower = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 0]
        self.upper = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 1]

    def solve(
        self, position: np.ndarray, rotation: np.ndarray, q_start: np.ndarray, iterations: int = 30
    ) -> np.ndarray:
        """Joint radians (5) that put the grasp site at ``position`` with ``rotation``.

        Starting from ``q_start`` (the previous step's answer) keeps consecutive solutions close,
        which is what makes the commanded motion smooth.
        """
        q = q_start.copy()
        jac_pos = np.zeros((3, self.model.nv))
        jac_rot = np.zeros((3, self.model.nv))
        for _ in range(iterations):
            error = self._pose_error(q, position, rotation)
            if error @ error < self.TOLERANCE**2:
                break
            mujoco.mj_jacSite(self.model, self.data, jac_pos, jac_rot, self.site)
            jac = np.vstack([jac_pos, self.ORIENTATION_WEIGHT * jac_rot])[:, self.dof_ids]
            step = jac.T @ np.linalg.solve(jac @ jac.T + self.DAMPING * np.eye(6), error)
            q = np.clip(q + step, self.lower, self.upper)
        return q

    def _pose_error(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Stacked position error and weighted small-angle rotation error at joint values ``q``."""
        self.data.qpos[self.qpos_ids] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # the Jacobian needs the dof frames it computes
        current_position = self.data.site_xpos[self.site]
        current_rotation = self.data.site_xmat[self.site].reshape(3, 3)
        # Half the sum of column cross products is the rotation vector for small errors.
        rotation_error = 0.5 * np.cross(current_rotation.T, rotation.T).sum(axis=0)
        return np.concatenate([position - current_position, self.ORIENTATION_WEIGHT * rotation_error])


class ScriptedExpert:
    """Plans a pick-and-place for ``cube_color`` and hands out one joint target per control step."""

    def __init__(self, sim: SO100Sim, cube_color: str = "red"):
        check_color(cube_color)
        self.sim = sim
        self.cube_color = cube_color
        self.ik = ArmIK(sim.model)
        self._trajectory = np.zeros((0, len(MOTOR_NAMES)))
        self._next = 0
        self.reset()

    @property
    def n_planned_steps(self) -> int:
        """How many control steps the current plan lasts."""
        return len(self._trajectory)

    @property
    def done(self) -> bool:
        """True once every planned command has been handed out."""
        return self._next >= len(self._trajectory)

    def reset(self) -> None:
        """Plan a new trajectory from the arm's current joints and the cube's current pose."""
        start = self.sim.joint_positions()
        waypoints = self._waypoints()
        first, *rest = waypoints
        pregrasp = self._solve(first, lerobot_to_sim(start)[:GRIPPER_INDEX])
        segments = [self._joint_segment(start, pregrasp, first.duration)]
        previous = first
        for waypoint in rest:
            segments.append(self._cartesian_segment(previous, waypoint, segments[-1][-1]))
            previous = waypoint
        self._trajectory = np.concatenate(segments)
        self._next = 0

    def act(self) -> np.ndarray:
        """The next joint target in LeRobot units (the last one again once the plan is done)."""
        command = self._trajectory[min(self._next, len(self._trajectory) - 1)]
        self._next += 1
        return command.copy()

    # ----- planning -------------------------------------------------------------------------
    def _waypoints(self) -> list[Waypoint]:
        cube = self.sim.cube_pose(self.cube_color)
        cube_xy = cube[:2]
        jaw_yaw = self._grasp_jaw_yaw(cube)
        jaw_dir = np.array([np.cos(jaw_yaw), np.sin(jaw_yaw)])
        approach_xy = cube_xy - APPROACH_OFFSET_TOWARD_MOVING_JAW * jaw_dir
        # Over the bin, keep the wrist roll the grasp used: same yaw relative to the arm's heading.
        bin_xy = self.sim.bin_center()[:2]
        bin_yaw = jaw_yaw + _heading(bin_xy) - _heading(approach_xy)
        floor_top = self.sim.bin_floor_height()

        def at(xy: np.ndarray, z: float) -> np.ndarray:
            return np.array([xy[0], xy[1], z])

        return [
            Waypoint(at(approach_xy, PREGRASP_HEIGHT), jaw_yaw, GRIPPER_OPEN, 1.3),
            Waypoint(at(approach_xy, GRASP_HEIGHT), jaw_yaw, GRIPPER_OPEN, 0.8),
            Waypoint(at(approach_xy, GRASP_HEIGHT), jaw_yaw, GRIPPER_CLOSED, 0.5),
            Waypoint(at(approach_xy, GRASP_HEIGHT), jaw_yaw, GRIPPER_CLOSED, 0.2),  # squeeze
            Waypoint(at(approach_xy, CARRY_HEIGHT), jaw_yaw, GRIPPER_CLOSED, 0.7),
            Waypoint(at(bin_xy, CARRY_HEIGHT), bin_yaw, GRIPPER_CLOSED, 1.5),
            Waypoint(at(bin_xy, floor_top + RELEASE_HEIGHT_ABOVE_FLOOR), bin_yaw, GRIPPER_CLOSED, 0.6),
            Waypoint(at(bin_xy, floor_top + RELEASE_HEIGHT_ABOVE_FLOOR), bin_yaw, GRIPPER_OPEN, 0.4),
            Waypoint(at(bin_xy, CARRY_HEIGHT), bin_yaw, GRIPPER_OPEN, 0.6),
        ]

    @staticmethod
    def _grasp_jaw_yaw(cube_pose: np.ndarray) -> float:
        """Jaw heading perpendicular to a cube face, picked to need the least wrist roll.

        With the tool pointing down and no wrist roll, the jaws open sideways to the arm's
        heading; the cube's faces repeat every 90 degrees, so one of four headings is within 45.
        The cube is assumed upright (as reset leaves it), so its yaw is read off the quaternion.
        """
        qw, _, _, qz = cube_pose[3:7]
        cube_yaw = 2 * np.arctan2(qz, qw)
        natural = _heading(cube_pose[:2]) + np.pi / 2
        quarter_turns = np.round((natural - cube_yaw) / (np.pi / 2))
        return float(cube_yaw + quarter_turns * np.pi / 2)

    def _solve(self, waypoint: Waypoint, q_start: np.ndarray) -> np.ndarray:
        """IK for a waypoint, returned as a full LeRobot-units command (with the gripper)."""
        q_arm = self.ik.solve(waypoint.position, top_down_rotation(waypoint.jaw_yaw), q_start, 200)
        return _with_gripper(q_arm, waypoint.gripper)

    def _joint_segment(self, start: np.ndarray, end: np.ndarray, duration: float) -> np.ndarray:
        progress = min_jerk(self._fractions(duration))[:, None]
        return start + progress * (end - start)

    def _cartesian_segment(self, a: Waypoint, b: Waypoint, previous: np.ndarray) -> np.ndarray:
        """Commands that move the grasp point from ``a`` to ``b`` along an arc around the base."""
        q_arm = lerobot_to_sim(previous)[:GRIPPER_INDEX]
        commands = []
        for s in min_jerk(self._fractions(b.duration)):
            position = _arc_point(a.position, b.position, s)
            jaw_yaw = a.jaw_yaw + s * (b.jaw_yaw - a.jaw_yaw)
            q_arm = self.ik.solve(position, top_down_rotation(jaw_yaw), q_arm)
            commands.append(_with_gripper(q_arm, a.gripper + s * (b.gripper - a.gripper)))
        return np.array(commands)

    def _fractions(self, duration: float) -> np.ndarray:
        """Progress fractions (0, 1] for each control step of a segment lasting ``duration``."""
        n_steps = max(1, round(duration / self.sim.control_dt))
        return np.arange(1, n_steps + 1) / n_steps


def _arc_point(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The point a fraction ``s`` of the way from ``a`` to ``b`` in cylindrical coordinates.

    Interpolating distance-from-base, heading and height (instead of a straight line) swings the
    arm around its pan axis: a straight line between two far-apart table points can pass right
    next to the base, where the pan joint would have to spin very fast.
    """
    radius_a, radius_b = np.linalg.norm(a[:2]), np.linalg.norm(b[:2])
    heading_a, heading_b = _heading(a[:2]), _heading(b[:2])
    radius = radius_a + s * (radius_b - radius_a)
    heading = heading_a + s * (heading_b - heading_a)
    height = a[2] + s * (b[2] - a[2])
    return np.array([radius * np.cos(heading), radius * np.sin(heading), height])


def _heading(xy: np.ndarray) -> float:
    """Direction of a table point seen from the shoulder-pan axis (the world origin)."""
    return float(np.arctan2(xy[1], xy[0]))


def _with_gripper(q_arm_rad: np.ndarray, gripper: float) -> np.ndarray:
    command = sim_to_lerobot(np.append(q_arm_rad, 0.0))
    command[GRIPPER_INDEX] = gripper
    return command


def run_expert_episode(
    env_or_sim,
    seed: int,
    color: str = "red",
    settle_s: float = 1.0,
    cubes: tuple[str, ...] | None = None,
) -> tuple[bool, int]:
    """Run one scripted episode; return ``(success, control steps taken)``.

    ``cubes`` are the colours on the table; ``None``: a sim gets ``default_cubes(color, seed)``, an
    env the table it was made with.

    Accepts an ``SO100PickPlaceEnv`` (stepped through the gym API, so it renders its cameras) or
    a bare ``SO100Sim`` (no rendering, much faster). After the plan ends the arm holds still for up
    to ``settle_s`` seconds so a dropped cube can come to rest.
    """
    if isinstance(env_or_sim, SO100Sim):
        return _run_on_sim(env_or_sim, seed, color, settle_s, cubes)
    return _run_on_env(env_or_sim, seed, color, settle_s, cubes)


def _run_on_sim(
    sim: SO100Sim, seed: int, color: str, settle_s: float, cubes: tuple[str, ...] | None
) -> tuple[bool, int]:
    sim.reset(seed, cube_color=color, cubes=cubes)
    expert = ScriptedExpert(sim, color)
    max_steps = expert.n_planned_steps + round(settle_s / sim.control_dt)
    for step in range(1, max_steps + 1):
        sim.apply_action(expert.act())
        sim.advance(sim.control_dt)
        if sim.is_success(color):
            return True, step
    return False, max_steps


def _run_on_env(
    env, seed: int, color: str, settle_s: float, cubes: tuple[str, ...] | None
) -> tuple[bool, int]:
    table = {} if cubes is None else {"cubes": cubes}  # None keeps the table the env was made with
    env.reset(seed=seed, options={"cube_color": color, **table})
    sim = env.unwrapped.sim
    expert = ScriptedExpert(sim, color)
    max_steps = expert.n_planned_steps + round(settle_s / sim.control_dt)
    for step in range(1, max_steps + 1):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            return bool(info["is_success"]), step
    return False, max_steps
