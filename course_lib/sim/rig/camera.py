"""``--robot.cameras='{front: {type: so100_rig}}'``: cameras that film the virtual rig's running scene.

On hardware a USB camera films the real arm; here the rig process renders its simulation when a
frame is asked for, and sends it over the control socket. The frame is always fresh, so ``read``,
``async_read`` and ``read_latest`` (what ``SOFollower.get_observation`` calls) all fetch a new one.

LeRobot finds the camera class from its config (``make_device_from_device_class``): ``RigCamera``
is looked up in this config's package, which is why ``course_lib.sim.rig`` exports it.

With ``follow_record_cues`` (the default) the camera also passes lerobot-record's announcements
("Recording episode 3", "Reset the environment": the lines the in-process expert leader listens
to) on to the rig, whose expert leader then demonstrates in step with the recorder's episodes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.cameras import CameraConfig
from lerobot.cameras.camera import Camera
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from course_lib.sim.rig.client import RigClient, RigError, RigNotRunning
from course_lib.sim.rig.settings import load_settings
from course_lib.sim.scene import CAMERAS
from course_lib.teleoperators.sim_leaders import RECORDING_CUE, RESET_CUE

_DEFAULTS = load_settings()


@CameraConfig.register_subclass("so100_rig")
@dataclass
class RigCameraConfig(CameraConfig):
    """A camera of the virtual rig (``python -m course_lib.sim.rig``)."""

    name: str = _DEFAULTS.camera_name
    """Which camera of the scene: ``front`` or ``wrist``."""
    fps: int | None = _DEFAULTS.fps
    width: int | None = _DEFAULTS.camera_width
    height: int | None = _DEFAULTS.camera_height
    rig: str | None = None
    """The rig's state folder; ``None``: the workspace's (``<COURSE_WORKSPACE>/rig``)."""
    follow_record_cues: bool = True
    """Forward lerobot-record's episode and reset announcements to the rig's expert leader."""

    def __post_init__(self) -> None:
        if self.name not in CAMERAS:
            raise ValueError(f"unknown rig camera {self.name!r}; valid cameras: {', '.join(CAMERAS)}")


class RigCamera(Camera):
    """Frames of one scene camera, rendered by the rig at the moment they are read."""

    def __init__(self, config: RigCameraConfig):
        super().__init__(config)
        self.config = config
        self.width = config.width or _DEFAULTS.camera_width
        self.height = config.height or _DEFAULTS.camera_height
        self.client: RigClient | None = None

    def __str__(self) -> str:
        return f"RigCamera({self.config.name})"

    @property
    def is_connected(self) -> bool:
        return self.client is not None

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        return [{"type": "so100_rig", "id": name, "name": name} for name in CAMERAS]

    def connect(self, warmup: bool = True) -> None:
        """Reach the rig (a clear error if none runs) and, by default, read one frame."""
        if self.client is not None:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        client = RigClient(self.config.rig)
        client.status()  # raises RigNotRunning, naming the command that starts the rig
        self.client = client
        if self.config.follow_record_cues:
            forward_record_cues(client.state.path)
        if warmup:
            self.read()

    def read(self) -> np.ndarray:
        if self.client is None:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")
        return self.client.frame(self.config.name, self.width, self.height)

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None


class _RecordCueForwarder(logging.Handler):
    """Hears lerobot-record's announcements (``log_say`` logs them) and tells the rig."""

    def __init__(self, state_dir: Path):
        super().__init__(logging.INFO)
        self.client = RigClient(state_dir)

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if message.startswith(RECORDING_CUE):
            self._send(record, "episode")
        elif message == RESET_CUE:
            self._send(record, "reset")

    def _send(self, record: logging.LogRecord, kind: str) -> None:
        try:
            self.client.cue(kind)
        except (RigError, RigNotRunning):
            self.handleError(record)  # logging's own report on stderr; recording goes on


_forwarder: _RecordCueForwarder | None = None


def forward_record_cues(state_dir: Path) -> None:
    """Install the forwarder on the root logger, once per process (a robot may have several cameras)."""
    global _forwarder
    if _forwarder is None:
        _forwarder = _RecordCueForwarder(state_dir)
        logging.getLogger().addHandler(_forwarder)
