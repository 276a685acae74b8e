"""The virtual rig's settings (``data/rig.json``) and the files it keeps in its state folder.

Both sides read this module: the rig process, and the programs that talk to it (LeRobot's
camera plugin, notebooks). It imports only the standard library and ``course_lib.config``, so a
camera plugin or ``--help`` pays nothing for it.
"""

from __future__ import annotations

import fcntl
import json
import os
from dataclasses import dataclass, fields
from pathlib import Path

from course_lib.config import DATA_DIR, load_config

SETTINGS_PATH = DATA_DIR / "rig.json"
ARMS: tuple[str, ...] = ("follower", "leader")
LEADER_MODES: tuple[str, ...] = ("hand", "expert")  # who moves the leader arm
START_HINT = "start it with: python -m course_lib.sim.rig"


def load_factor() -> float:
    """How many times slower than an idle machine this one is now: runnable processes per core, at least 1.

    The rig runs in real time and its waits (a servo reply, a hand's move, a start) are sized for a
    laptop with nothing else to do; each is stretched by this factor, measured when the wait begins,
    so that two busy programs beside the course slow it down instead of breaking it.
    """
    return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


@dataclass(frozen=True)
class RigSettings:
    """The rig's defaults; ``data/README.md`` explains each one."""

    mount_seed: int
    scene_seed: int
    cube_color: str
    fps: int
    physics_tick_s: float
    max_catch_up_s: float
    hand_speed_deg_s: float
    expert_pause_s: float
    camera_name: str
    camera_width: int
    camera_height: int
    state_folder: str
    ready_timeout_s: float


def load_settings(path: Path = SETTINGS_PATH) -> RigSettings:
    """Read ``rig.json``; a missing or unknown key is named, so a typo in the file is easy to fix."""
    values = json.loads(path.read_text())
    expected = {f.name for f in fields(RigSettings)}
    if set(values) != expected:
        raise ValueError(
            f"{path}: unknown keys {sorted(set(values) - expected)}, missing keys {sorted(expected - set(values))}"
        )
    return RigSettings(**values)


@dataclass(frozen=True)
class StateFolder:
    """Where one rig keeps its motors' memory, its ports and its control socket."""

    path: Path

    @classmethod
    def resolve(cls, path: Path | str | None = None) -> StateFolder:
        """``path``, or ``<workspace>/rig`` (``COURSE_WORKSPACE``) when none is given."""
        if path is None:
            path = load_config().workspace / load_settings().state_folder
        return cls(Path(path).expanduser().resolve())

    @property
    def socket(self) -> Path:
        return self.path / "rig.sock"

    @property
    def lock(self) -> Path:
        """Holds the running rig's pid; the rig keeps it locked, so a second rig here is refused."""
        return self.path / "rig.pid"

    def running_pid(self) -> int | None:
        """The pid of the rig that runs on this folder now, or ``None``."""
        try:
            lock_file = open(self.lock)
        except FileNotFoundError:
            return None
        with lock_file:
            try:
                fcntl.flock(lock_file, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:  # a running rig holds the lock
                return int(lock_file.read().strip() or -1)
            return None  # a file left by a rig that has stopped

    @property
    def log(self) -> Path:
        """The output of a rig started by :func:`course_lib.sim.rig.start_rig`."""
        return self.path / "rig.log"

    def motors(self, arm: str) -> Path:
        """The arm's servo memory (EEPROM and mounting offsets): it survives restarts, like real motors."""
        return self.path / f"{arm}.json"

    def port_link(self, arm: str) -> Path:
        """A stable name for the arm's pseudo-terminal, whose ``/dev/pts/N`` changes at every start."""
        return self.path / f"{arm}.port"
