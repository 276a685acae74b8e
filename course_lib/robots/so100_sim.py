"""The simulated SO-100 as a LeRobot ``Robot``: the same features, the same calls, no hardware.

``lerobot-record --robot.type=so100_sim ...`` builds this class exactly as it builds the real
``so100_follower``: it reads ``observation_features``/``action_features`` to lay out the dataset,
calls ``get_observation()`` and ``send_action()`` once per frame, and reads ``self.cameras``. The
only difference a learner meets is that ``connect()`` starts a MuJoCo scene instead of opening a
serial port.

Like a real arm, the simulated one moves in real time (``real_time=True``, the default): each
``send_action()`` advances the physics by the wall time since the previous one, in whole frames.
A record loop that falls behind its fps (a busy CPU) then records fewer frames of the same motion,
instead of slowing the world down, so an episode of ``episode_time_s`` seconds holds a whole
demonstration at any loop rate. The course's fast recorder sets ``real_time=False``: one frame
per call, as fast as the CPU allows.

Teleoperators that live in the same process (the scripted "virtual leader arm") find the running
simulation by name through :func:`running_session`; a real leader arm would instead be a second
USB device.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from lerobot.cameras import CameraConfig
from lerobot.cameras.camera import Camera
from lerobot.robots import Robot, RobotConfig
from lerobot.robots.utils import ensure_safe_goal_position
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from course_lib.sim import CAMERAS, SO100Sim
from course_lib.sim.randomize import Randomization, look_for_episode
from course_lib.sim.scene import check_color, check_cubes
from course_lib.sim.units import FEATURE_NAMES, clip_to_limits

DEFAULT_FPS = 30
MAX_CATCH_UP_S = 0.2
"""Most simulated time one ``send_action`` may catch up after a stall of the loop.

A longer stall slows the simulated world down instead: the arm then never moves further between
two recorded frames than it does in 0.2 s (about 25 degrees at the expert's fastest), so a bigger
jump in a recording is a scene that was re-laid, not motion (``course_lib.datasets`` checks it)."""


@CameraConfig.register_subclass("so100_sim_camera")
@dataclass
class SimCameraConfig(CameraConfig):
    """A camera of the simulated scene; ``name`` picks which (defaults to the robot's camera key)."""

    name: str | None = None
    fps: int | None = DEFAULT_FPS
    width: int | None = 640
    height: int | None = 480


class SimCamera(Camera):
    """Renders one MuJoCo camera on demand: a frame is always fresh, so every read path renders."""

    def __init__(self, config: SimCameraConfig, name: str):
        super().__init__(config)
        if name not in CAMERAS:
            raise ValueError(f"unknown simulated camera {name!r}; valid cameras: {', '.join(CAMERAS)}")
        self.name = name
        self.sim: SO100Sim | None = None

    @property
    def is_connected(self) -> bool:
        return self.sim is not None

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        return [{"type": "so100_sim_camera", "id": name} for name in CAMERAS]

    def attach(self, sim: SO100Sim) -> None:
        """Give the camera the scene to render; the robot calls this when it connects."""
        self.sim = sim

    def connect(self, warmup: bool = True) -> None:
        if self.sim is None:
            raise RuntimeError(f"camera {self.name!r} has no scene: connect the so100_sim robot first")

    def read(self) -> np.ndarray:
        if self.sim is None:
            raise DeviceNotConnectedError(f"camera {self.name!r} is not connected")
        frame = self.sim.render(self.name, self.height, self.width)
        if frame is None or frame.size == 0:
            raise RuntimeError(f"camera {self.name!r} returned no frame; check the renderer with python -m course_lib.doctor")
        return frame

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        self.sim = None


def default_cameras() -> dict[str, CameraConfig]:
    return {"front": SimCameraConfig(), "wrist": SimCameraConfig()}


@RobotConfig.register_subclass("so100_sim")
@dataclass
class SO100SimRobotConfig(RobotConfig):
    """Settings of the simulated follower arm (``--robot.<field>=...`` on LeRobot's CLIs)."""

    cube_color: str = "red"
    """The cube the task is about; the other cubes on the table are distractors."""
    cubes: tuple[str, ...] | None = None
    """The colours on the table (must include ``cube_color``); ``None``: red and blue for a red or blue
    task, as in every existing dataset, else the task's cube and one other drawn from the scene's seed."""
    seed: int | None = None
    """Scene ``k`` of a session is randomised with ``seed + k``. ``None`` draws a fresh seed at every
    connect (and logs it), so a resumed recording gets new scenes instead of repeating the first ones;
    pass the logged ``--robot.seed`` to replay a session exactly."""
    randomize_looks: bool = False
    """Domain randomization (``course_lib.sim.randomize``): every scene under its own light, camera pose and
    paint, drawn from ``Randomization()``'s default ranges by the scene's seed, as the course's recorder does
    with ``RecordConfig.randomize``. Off: every scene looks as the model file paints it."""
    session: str = "so100_sim"
    """Name under which in-process teleoperators find this arm's simulation."""
    fps: int = DEFAULT_FPS
    """Frames per second of the control loop; one frame is ``1/fps`` seconds of simulated time."""
    real_time: bool = True
    """Advance the physics by the wall time between ``send_action`` calls (whole frames, at least one).
    ``False``: exactly one frame per call, for loops that run faster than real time."""
    max_relative_target: float | None = None
    """Largest per-step joint change in degrees, as on the real arm; ``None`` disables the cap."""
    cameras: dict[str, CameraConfig] = field(default_factory=default_cameras)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_color(self.cube_color)
        if self.cubes is not None:
            self.cubes = check_cubes(self.cubes, self.cube_color)
        for key, camera in self.cameras.items():
            if not isinstance(camera, SimCameraConfig):
                raise ValueError(f"camera {key!r} must be of type so100_sim_camera, got {camera.type!r}")


@dataclass
class SimSession:
    """What an in-process teleoperator may use of a connected simulated arm."""

    sim: SO100Sim
    cube_color: str
    seed: int
    scenes: int = 0
    clock: Callable[[], float] = time.perf_counter
    """The wall clock robot and leaders share (``lerobot-record``'s own); tests substitute a fake one."""
    cubes: tuple[str, ...] | None = None
    """The colours on the table; ``None``: ``default_cubes(cube_color, seed)`` of each scene."""
    randomization: Randomization | None = None
    """How far each scene's look may vary; ``None``: never."""

    def new_scene(self) -> None:
        """Lay out a fresh, randomised scene: what a person does between two real recordings."""
        seed = self.seed + self.scenes
        look = None if self.randomization is None else look_for_episode(seed, self.randomization)
        self.sim.reset(seed=seed, cube_color=self.cube_color, cubes=self.cubes, look=look)
        self.scenes += 1


_SESSIONS: dict[str, SimSession] = {}


def running_session(name: str) -> SimSession:
    """The session a connected ``so100_sim`` robot registered under ``name``."""
    if name not in _SESSIONS:
        raise RuntimeError(
            f"no connected so100_sim robot with session {name!r} in this process. "
            f"Simulated leader arms drive a simulated follower: use --robot.type=so100_sim "
            f"(and the same --robot.session / --teleop.session)."
        )
    return _SESSIONS[name]


class SO100SimRobot(Robot):
    """A MuJoCo SO-100 follower with the observation and action features of ``so100_follower``."""

    config_class = SO100SimRobotConfig
    name = "so100_sim"

    def __init__(self, config: SO100SimRobotConfig):
        super().__init__(config)
        self.config = config
        self.cameras = {
            key: SimCamera(camera, camera.name or key) for key, camera in config.cameras.items()
        }
        self.session: SimSession | None = None
        self.clipped_actions = 0
        self._last_send: float | None = None
        self._owed_s = 0.0

    @property
    def observation_features(self) -> dict[str, Any]:
        images = {key: (cam.height, cam.width, 3) for key, cam in self.cameras.items()}
        return {**dict.fromkeys(FEATURE_NAMES, float), **images}

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(FEATURE_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self.session is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # simulated joints report exact angles; there is nothing to calibrate

    def calibrate(self) -> None:
        """Nothing to do: the simulated encoders are already zeroed."""

    def configure(self) -> None:
        """Nothing to do: the simulated servos need no PID gains written."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        self.session = SimSession(SO100Sim(), self.config.cube_color, self._scene_seed(), cubes=self.config.cubes,
                                  randomization=Randomization() if self.config.randomize_looks else None)
        self.session.new_scene()
        self._last_send, self._owed_s = None, 0.0
        for camera in self.cameras.values():
            camera.attach(self.session.sim)
            camera.connect()
        _SESSIONS[self.config.session] = self.session

    def _scene_seed(self) -> int:
        """The configured seed, or a fresh one that is logged so the session can be replayed."""
        if self.config.seed is not None:
            return self.config.seed
        seed = int(np.random.default_rng().integers(2**31))
        logging.info(f"so100_sim: scenes of this session are seeded from {seed}; replay them with --robot.seed={seed}")
        return seed

    @property
    def sim(self) -> SO100Sim:
        if self.session is None:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")
        return self.session.sim

    def get_observation(self) -> dict[str, Any]:
        joints = dict(zip(FEATURE_NAMES, self.sim.joint_positions().tolist()))
        return {**joints, **{key: cam.read() for key, cam in self.cameras.items()}}

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Command joint targets and advance the simulation by the frames due (see ``real_time``).

        Returns the action actually applied (after the relative-step cap and the joint limits),
        which is what LeRobot records.
        """
        missing = [name for name in FEATURE_NAMES if name not in action]
        if missing:
            raise KeyError(f"action lacks {missing}; expected keys {FEATURE_NAMES}")
        goal = {name: float(action[name]) for name in FEATURE_NAMES}
        if self.config.max_relative_target is not None:
            present = dict(zip(FEATURE_NAMES, self.sim.joint_positions().tolist()))
            goal = ensure_safe_goal_position(
                {name: (goal[name], present[name]) for name in FEATURE_NAMES}, self.config.max_relative_target
            )
        target = np.array([goal[name] for name in FEATURE_NAMES])
        self.clipped_actions += self.sim.apply_action(target)
        self.sim.advance(self._frames_due() / self.config.fps)
        return dict(zip(FEATURE_NAMES, clip_to_limits(target)[0].tolist()))

    def _frames_due(self) -> int:
        """Whole frames of wall time since the previous call, carrying the rest to the next one.

        An on-time loop gets exactly one frame per call and a loop at 12.8 Hz about 2.3, so the
        simulated world keeps pace with the wall clock; a stall catches up at most
        ``MAX_CATCH_UP_S``. At least one frame, so every command has an effect.
        """
        now = self.session.clock()
        if not self.config.real_time or self._last_send is None:
            self._last_send = now
            return 1
        frame_s = 1.0 / self.config.fps
        owed = min(self._owed_s + now - self._last_send, MAX_CATCH_UP_S)
        frames = max(1, round(owed / frame_s))
        # A loop faster than fps runs ahead by at most half a frame: no debt a later stall must repay.
        self._owed_s, self._last_send = max(owed - frames * frame_s, -frame_s / 2), now
        return frames

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        for camera in self.cameras.values():
            camera.disconnect()
        _SESSIONS.pop(self.config.session, None)
        self.sim.close()
        self.session = None
