"""The simulated SO-100 as a LeRobot ``Robot``: the same features, the same calls, no hardware.

``lerobot-record --robot.type=so100_sim ...`` builds this class exactly as it builds the real
``so100_follower``: it reads ``observation_features``/``action_features`` to lay out the dataset,
calls ``get_observation()`` and ``send_action()`` once per frame, and reads ``self.cameras``. The
only differences a learner meets are that ``connect()`` starts a MuJoCo scene instead of opening a
serial port, and that each ``send_action()`` advances simulated time by one frame (``1/fps``), so
the loop's wall-clock pacing decides how fast the simulation runs.

Teleoperators that live in the same process (the scripted "virtual leader arm") find the running
simulation by name through :func:`running_session`; a real leader arm would instead be a second
USB device.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from lerobot.cameras import CameraConfig
from lerobot.cameras.camera import Camera
from lerobot.robots import Robot, RobotConfig
from lerobot.robots.utils import ensure_safe_goal_position
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from course_lib.sim import CAMERAS, CUBE_COLORS, SO100Sim
from course_lib.sim.units import FEATURE_NAMES, clip_to_limits

DEFAULT_FPS = 30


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
    """The cube the task is about; the scene always holds every colour, so the other is a distractor."""
    seed: int = 0
    """Scene ``k`` of a session (episode ``k``) is randomised with ``seed + k``: recordings are reproducible."""
    session: str = "so100_sim"
    """Name under which in-process teleoperators find this arm's simulation."""
    fps: int = DEFAULT_FPS
    """Frames per second of the control loop: each ``send_action`` advances ``1/fps`` seconds."""
    max_relative_target: float | None = None
    """Largest per-step joint change in degrees, as on the real arm; ``None`` disables the cap."""
    cameras: dict[str, CameraConfig] = field(default_factory=default_cameras)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cube_color not in CUBE_COLORS:
            raise ValueError(f"unknown cube_color {self.cube_color!r}; valid colours: {', '.join(CUBE_COLORS)}")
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

    def new_scene(self) -> None:
        """Lay out a fresh, randomised scene: what a person does between two real recordings."""
        self.sim.reset(seed=self.seed + self.scenes, cube_color=self.cube_color)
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
        self.session = SimSession(SO100Sim(), self.config.cube_color, self.config.seed)
        self.session.new_scene()
        for camera in self.cameras.values():
            camera.attach(self.session.sim)
            camera.connect()
        _SESSIONS[self.config.session] = self.session

    @property
    def sim(self) -> SO100Sim:
        if self.session is None:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")
        return self.session.sim

    def get_observation(self) -> dict[str, Any]:
        joints = dict(zip(FEATURE_NAMES, self.sim.joint_positions().tolist()))
        return {**joints, **{key: cam.read() for key, cam in self.cameras.items()}}

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Command joint targets for one frame and advance the simulation by ``1/fps``.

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
        self.sim.advance(1.0 / self.config.fps)
        return dict(zip(FEATURE_NAMES, clip_to_limits(target)[0].tolist()))

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        for camera in self.cameras.values():
            camera.disconnect()
        _SESSIONS.pop(self.config.session, None)
        self.sim.close()
        self.session = None
