"""``SO100Sim``: the simulated SO-100 arm, table, bin and cubes, spoken to in LeRobot units."""

from pathlib import Path

import mujoco
import numpy as np

from course_lib.sim.look import Appearance, Look
from course_lib.sim.rendering import RendererCache
from course_lib.sim.units import MOTOR_NAMES, clip_to_limits, lerobot_to_sim, sim_to_lerobot

MODEL_PATH = Path(__file__).with_name("so100.xml")

CUBE_COLORS: tuple[str, ...] = ("red", "blue", "green", "yellow", "purple")
# The table of every dataset recorded before there were more colours: a reset that names a red or
# blue task lays out exactly these two cubes, with the same random draws as always.
DEFAULT_CUBES: tuple[str, ...] = ("red", "blue")
CAMERAS: tuple[str, ...] = ("front", "wrist")
CONTROL_DT = 1.0 / 30.0  # one LeRobot action per frame of a 30 fps dataset

CUBE_HALF_SIZE = 0.0125
# Cubes are placed where a top-down grasp can reach them: this far from the shoulder-pan axis,
# within this range of directions (radians, 0 = straight ahead along +x).
CUBE_RADIUS_RANGE = (0.09, 0.23)
CUBE_AZIMUTH_RANGE = (np.deg2rad(-45.0), np.deg2rad(75.0))
MIN_CUBE_SPACING = 0.07  # centre to centre, so the open jaws never straddle both cubes
BIN_CLEARANCE = 0.095  # per axis, cube centre to bin centre: the open jaws must clear the walls
# Rejection sampling gives up after this many draws for one cube, instead of looping forever on a
# table too full to take it. Five cubes fit: over 10,000 seeds (half with a pinned cube) the most
# any cube needed was 105 draws, but four badly placed cubes could in principle leave no room.
MAX_PLACEMENT_DRAWS = 10_000

# Cubes not on the table wait here, 1.5 m below the opaque floor (z = -0.74) where no camera sees
# them, one slot per colour, 10 cm apart so they never touch.
PARKING_Z = -1.5
PARKING_SPACING = 0.1

# The pose the arm starts each episode in (LeRobot units): jaws 8 cm above the table, part open.
HOME_POSE = np.array([0.0, -25.0, 15.0, 85.0, 0.0, 30.0])


def task_for(color: str) -> str:
    """The language instruction for picking the ``color`` cube."""
    check_color(color)
    return f"pick the {color} cube and place it in the bin"


def check_color(color: str) -> None:
    if color not in CUBE_COLORS:
        raise ValueError(f"unknown cube color {color!r}; valid colors: {', '.join(CUBE_COLORS)}")


def default_cubes(cube_color: str, seed: int | None) -> tuple[str, ...]:
    """The cubes on the table when a reset names only the task's colour.

    A red or blue task keeps ``DEFAULT_CUBES``, the table of every existing dataset. Any other
    colour gets one distractor, drawn from its own generator (seeded with ``[seed, 1]``) so the
    scene's generator, and with it every layout a seed has always meant, is left untouched.
    """
    check_color(cube_color)
    if cube_color in DEFAULT_CUBES:
        return DEFAULT_CUBES
    rng = np.random.default_rng(None if seed is None else [seed, 1])
    others = [color for color in CUBE_COLORS if color != cube_color]
    return (cube_color, others[rng.integers(len(others))])


def check_cubes(cubes, cube_color: str) -> tuple[str, ...]:
    """Return ``cubes`` as a tuple if it is a table for a ``cube_color`` task; else raise, naming the problem."""
    if isinstance(cubes, str) or not isinstance(cubes, (tuple, list)):
        raise ValueError(f"cubes must be a tuple of cube colors such as {DEFAULT_CUBES}, got {cubes!r}")
    unknown = [color for color in cubes if color not in CUBE_COLORS]
    if unknown:
        raise ValueError(f"unknown cube colors {unknown} in cubes; valid colors: {', '.join(CUBE_COLORS)}")
    repeated = sorted({color for color in cubes if cubes.count(color) > 1})
    if repeated:
        raise ValueError(f"cubes {tuple(cubes)} names {repeated} more than once; there is one cube per color")
    if cube_color not in cubes:
        raise ValueError(
            f"cubes {tuple(cubes)} leaves out the task's {cube_color!r} cube; add it to cubes or pick "
            f"cube_color from them"
        )
    return tuple(cubes)


def clear_of_bin(xy: np.ndarray, bin_xy: np.ndarray) -> bool:
    """Whether a cube at ``xy`` is far enough from the bin for the open jaws to clear its walls."""
    return bool(np.any(np.abs(xy - bin_xy) >= BIN_CLEARANCE))


def reachable_region(bin_xy: np.ndarray) -> str:
    """Where a cube may be placed, in words, for error messages."""
    (r_lo, r_hi), (az_lo, az_hi) = CUBE_RADIUS_RANGE, np.rad2deg(CUBE_AZIMUTH_RANGE)
    return (
        f"{r_lo:g} to {r_hi:g} m from the shoulder-pan axis at (0, 0), at {az_lo:g} to {az_hi:g} degrees "
        f"from +x (counter-clockwise), and at least {BIN_CLEARANCE:g} m along x or y from the bin "
        f"centre ({bin_xy[0]:g}, {bin_xy[1]:g})"
    )


def check_cube_xy(cube_xy, bin_xy: np.ndarray) -> np.ndarray:
    """Return ``cube_xy`` as an array if a top-down grasp can reach it; else raise, naming the region.

    An off-table cube falls forever and a NaN one makes MuJoCo reset itself (and write
    ``MUJOCO_LOG.TXT``), so a bad position is refused before it reaches the simulation.
    """
    try:
        xy = np.asarray(cube_xy, dtype=float)
    except (TypeError, ValueError):
        xy = None
    if xy is None or xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"cube_xy must be two finite numbers (x, y) in metres, got {cube_xy!r}")
    radius, azimuth = np.hypot(*xy), np.arctan2(xy[1], xy[0])
    reachable = (
        CUBE_RADIUS_RANGE[0] <= radius <= CUBE_RADIUS_RANGE[1]
        and CUBE_AZIMUTH_RANGE[0] <= azimuth <= CUBE_AZIMUTH_RANGE[1]
        and clear_of_bin(xy, bin_xy)
    )
    if not reachable:
        raise ValueError(
            f"cube_xy {tuple(xy.tolist())} is outside the reachable region (it lies {radius:.3f} m from the "
            f"shoulder-pan axis, at {np.rad2deg(azimuth):.1f} degrees): use a point "
            f"{reachable_region(bin_xy)}"
        )
    return xy


class SO100Sim:
    """Owns the MuJoCo model and state; every joint value in or out is in LeRobot units."""

    control_dt: float = CONTROL_DT
    render_fps: int = round(1.0 / CONTROL_DT)

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.data = mujoco.MjData(self.model)
        self._renderers = RendererCache(self.model)
        self._appearance = Appearance(self.model)
        self._arm_qpos = np.array([self.model.joint(m).qposadr[0] for m in MOTOR_NAMES])
        self._arm_dofs = np.array([self.model.joint(m).dofadr[0] for m in MOTOR_NAMES])
        self._jaw_geoms = {self.model.geom(name).id for name in ("fixed_jaw", "moving_jaw")}
        self._bin_floor = self.model.geom("bin_floor").id
        self.physics_steps_per_control = round(CONTROL_DT / self.model.opt.timestep)
        self.reset(seed=0)

    # ----- episode set-up -------------------------------------------------------------------
    def reset(
        self,
        seed: int | None = None,
        cube_color: str = "red",
        cube_xy: tuple[float, float] | None = None,
        cubes: tuple[str, ...] | None = None,
        look: Look | None = None,
    ) -> None:
        """Put the arm at ``HOME_POSE`` and the ``cubes`` at random, separate, reachable spots.

        ``cubes`` are the colours on the table (they must include ``cube_color``); ``None`` means
        ``default_cubes(cube_color, seed)``. The others are parked out of sight. ``cube_xy`` pins
        the ``cube_color`` cube's position (the rest stay random). ``look`` changes the light, the
        front camera's pose or the paint for this episode (``None``: as recorded). Everything
        is checked, and the layout drawn, before anything changes, so a refused reset leaves the
        scene as it was.
        """
        check_color(cube_color)
        cubes = default_cubes(cube_color, seed) if cubes is None else check_cubes(cubes, cube_color)
        if cube_xy is not None:
            cube_xy = check_cube_xy(cube_xy, self.bin_center()[:2])
        layout = self._draw_layout(np.random.default_rng(seed), cubes, cube_color, cube_xy)
        mujoco.mj_resetData(self.model, self.data)
        self._set_arm(HOME_POSE)
        for color in CUBE_COLORS:
            if color not in cubes:
                self._park_cube(color)
        for color, xy, yaw in layout:
            self._place_cube(color, xy, yaw)
        self._cubes = cubes
        self._appearance.apply(look or Look(), cube_color)
        mujoco.mj_forward(self.model, self.data)

    def cubes_on_table(self) -> tuple[str, ...]:
        """The colours laid out by the last reset, in the order their positions were drawn."""
        return self._cubes

    def _draw_layout(
        self,
        rng: np.random.Generator,
        cubes: tuple[str, ...],
        cube_color: str,
        cube_xy: np.ndarray | None,
    ) -> list[tuple[str, np.ndarray, float]]:
        """``(colour, xy, yaw)`` of each table cube, drawn in the order of ``cubes`` (a pinned cube first).

        The order of the draws is what a seed means: ``("red", "blue")`` draws exactly what the
        two-cube scene always drew, so existing datasets and evaluations keep their scenes.
        """
        layout: list[tuple[str, np.ndarray, float]] = []
        if cube_xy is not None:
            layout.append((cube_color, cube_xy, rng.uniform(-np.pi / 4, np.pi / 4)))
        for color in cubes:
            if cube_xy is not None and color == cube_color:
                continue
            xy = self._sample_cube_xy(rng, [placed for _, placed, _ in layout], len(cubes))
            layout.append((color, xy, rng.uniform(-np.pi / 4, np.pi / 4)))
        return layout

    def _set_arm(self, pose_lerobot: np.ndarray) -> None:
        q = lerobot_to_sim(pose_lerobot)
        self.data.qpos[self._arm_qpos] = q
        self.data.qvel[self._arm_dofs] = 0.0
        self.data.ctrl[:] = q

    def _sample_cube_xy(self, rng: np.random.Generator, placed: list[np.ndarray], n_cubes: int) -> np.ndarray:
        """Rejection-sample a point in the reachable annulus, away from the bin and other cubes."""
        bin_xy = self.bin_center()[:2]
        for _ in range(MAX_PLACEMENT_DRAWS):
            # sqrt makes the samples uniform over the annulus' area, not crowded near the base.
            r_lo, r_hi = CUBE_RADIUS_RANGE
            radius = np.sqrt(rng.uniform(r_lo**2, r_hi**2))
            azimuth = rng.uniform(*CUBE_AZIMUTH_RANGE)
            xy = radius * np.array([np.cos(azimuth), np.sin(azimuth)])
            near_cube = any(np.linalg.norm(xy - other) < MIN_CUBE_SPACING for other in placed)
            if clear_of_bin(xy, bin_xy) and not near_cube:
                return xy
        raise ValueError(
            f"found no free spot for cube {len(placed) + 1} of {n_cubes} after {MAX_PLACEMENT_DRAWS} draws: "
            f"cubes must lie {MIN_CUBE_SPACING:g} m apart, {reachable_region(bin_xy)}; put fewer cubes on "
            f"the table or pin cube_xy elsewhere"
        )

    def _place_cube(self, color: str, xy: np.ndarray, yaw: float) -> None:
        adr = self.model.joint(f"{color}_cube_joint").qposadr[0]
        self.data.qpos[adr : adr + 3] = (xy[0], xy[1], CUBE_HALF_SIZE)
        self.data.qpos[adr + 3 : adr + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        self.model.body_gravcomp[self.model.body(f"{color}_cube").id] = 0.0  # it falls onto the table

    def _park_cube(self, color: str) -> None:
        """Hold an unused cube still in its slot below the floor, out of every camera's view.

        Gravity compensation cancels its weight exactly, so it floats where it is put, touching
        nothing, instead of falling forever.
        """
        adr = self.model.joint(f"{color}_cube_joint").qposadr[0]
        slot_x = PARKING_SPACING * CUBE_COLORS.index(color)
        self.data.qpos[adr : adr + 7] = (slot_x, 0.0, PARKING_Z, 1.0, 0.0, 0.0, 0.0)
        self.model.body_gravcomp[self.model.body(f"{color}_cube").id] = 1.0

    def set_arm_pose(self, pose_lerobot: np.ndarray) -> None:
        """Put the arm at ``pose_lerobot`` at once (no motion), e.g. to render a scene with the arm anywhere."""
        self._set_arm(clip_to_limits(np.asarray(pose_lerobot, dtype=float))[0])
        mujoco.mj_forward(self.model, self.data)

    def put_in_bin(self, color: str, offset_xy: np.ndarray = (0.0, 0.0)) -> None:
        """Lay the ``color`` cube on the bin's floor, ``offset_xy`` from its centre (a finished task, for a render)."""
        check_color(color)
        adr = self.model.joint(f"{color}_cube_joint").qposadr[0]
        centre = self.bin_center()[:2] + np.asarray(offset_xy, dtype=float)
        self.data.qpos[adr : adr + 3] = (centre[0], centre[1], self.bin_floor_height() + CUBE_HALF_SIZE)
        self.model.body_gravcomp[self.model.body(f"{color}_cube").id] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def nudge_cube(self, color: str, offset_xy: np.ndarray) -> None:
        """Slide a resting cube across the table, as a bumped table would (used to spoil demos)."""
        check_color(color)
        adr = self.model.joint(f"{color}_cube_joint").qposadr[0]
        self.data.qpos[adr : adr + 2] += np.asarray(offset_xy, dtype=float)
        mujoco.mj_forward(self.model, self.data)

    # ----- control --------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Measured joint positions in LeRobot units (degrees; gripper 0-100)."""
        return sim_to_lerobot(self.data.qpos[self._arm_qpos])

    def apply_action(self, action: np.ndarray) -> int:
        """Set joint position targets (LeRobot units); return how many had to be clipped.

        Out-of-range targets are clipped like the real arm's firmware limits would; NaN or a
        wrong shape is a bug in the caller, so it raises instead of moving the arm somewhere odd.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (len(MOTOR_NAMES),):
            raise ValueError(
                f"action must have shape ({len(MOTOR_NAMES)},) for joints {list(MOTOR_NAMES)}, "
                f"got shape {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            bad = [m for m, v in zip(MOTOR_NAMES, action) if not np.isfinite(v)]
            raise ValueError(f"action contains NaN or inf for joints {bad}: {action.tolist()}")
        clipped, n_clipped = clip_to_limits(action)
        self.data.ctrl[:] = lerobot_to_sim(clipped)
        return n_clipped

    def step(self, n_physics_steps: int = 1) -> None:
        """Advance the physics by ``n_physics_steps`` timesteps."""
        mujoco.mj_step(self.model, self.data, nstep=n_physics_steps)

    def advance(self, seconds: float) -> None:
        """Advance the physics by (the nearest whole number of timesteps to) ``seconds``."""
        self.step(max(1, round(seconds / self.model.opt.timestep)))

    @property
    def time(self) -> float:
        return float(self.data.time)

    # ----- observation ----------------------------------------------------------------------
    def render(self, camera: str = "front", height: int = 480, width: int = 640) -> np.ndarray:
        """Render ``camera`` as an ``(height, width, 3)`` uint8 image."""
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; valid cameras: {', '.join(CAMERAS)}")
        return self._renderers.render(self.data, camera, height, width)

    def cube_pose(self, color: str) -> np.ndarray:
        """The ``color`` cube's pose: ``[x, y, z, qw, qx, qy, qz]`` in metres, world frame."""
        check_color(color)
        adr = self.model.joint(f"{color}_cube_joint").qposadr[0]
        return self.data.qpos[adr : adr + 7].copy()

    def grasp_position(self) -> np.ndarray:
        """World position of the grasp point between the jaws."""
        return self.data.site("grasp").xpos.copy()

    def bin_center(self) -> np.ndarray:
        """World position of the bin's centre, on the table top (the bin never moves)."""
        return self.model.body("bin").pos.copy()

    def bin_floor_height(self) -> float:
        """Height of the bin's inside floor above the table."""
        return float(self.bin_center()[2] + 2 * self.model.geom_size[self._bin_floor][2])

    # ----- success --------------------------------------------------------------------------
    def is_success(self, color: str) -> bool:
        """True when the ``color`` cube rests inside the bin and the gripper has let go of it."""
        return self._cube_in_bin(color) and not self.cube_touches_jaws(color)

    def _cube_in_bin(self, color: str) -> bool:
        position = self.cube_pose(color)[:3]
        offset = position[:2] - self.bin_center()[:2]
        inner_half = self.model.geom_size[self._bin_floor][0] - 0.005  # minus the wall thickness
        inside = np.all(np.abs(offset) < inner_half)
        resting_low = position[2] < self.bin_floor_height() + 1.6 * CUBE_HALF_SIZE
        return bool(inside and resting_low)

    def cube_touches_jaws(self, color: str) -> bool:
        """Whether either jaw is in contact with the ``color`` cube (i.e. it may be held)."""
        cube = self.model.geom(f"{color}_cube").id
        for contact in self.data.contact[: self.data.ncon]:
            pair = {contact.geom1, contact.geom2}
            if cube in pair and pair & self._jaw_geoms:
                return True
        return False

    def close(self) -> None:
        self._renderers.close()
