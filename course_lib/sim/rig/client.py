"""Talk to a running rig (:class:`RigClient`), or start one for a notebook or a test (:func:`start_rig`).

>>> with start_rig() as rig:                      # doctest: +SKIP
...     rig.client.move_by_hand("follower", {"elbow_flex": 30.0})
...     print(rig.follower_port)                  # give it to LeRobot as --robot.port
"""

from __future__ import annotations

import atexit
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from course_lib.scheduling import normal_priority
from course_lib.sim.rig.protocol import read_message, write_message
from course_lib.sim.rig.settings import START_HINT, StateFolder, load_factor, load_settings

LOG_TAIL_LINES = 30  # of the rig's output, shown when it fails to start


class RigError(RuntimeError):
    """The rig refused a request; the message says why."""


class RigNotRunning(ConnectionError):
    """No rig answers on this state folder."""


class RigClient:
    """Requests to the rig of one state folder, over its control socket; safe to share between threads.

    Every wait here is given for an idle machine and stretched by the load measured when it begins
    (:func:`~course_lib.sim.rig.settings.load_factor`).
    """

    def __init__(self, state_dir: Path | str | None = None, timeout_s: float = 10.0):
        self.state = StateFolder.resolve(state_dir)
        self.timeout_s = timeout_s
        self._socket: socket.socket | None = None
        self._stream = None
        self._lock = threading.Lock()

    def request(self, command: str, **arguments: Any) -> tuple[dict[str, Any], bytes]:
        """Send one command; return the reply and its payload, or raise :class:`RigError`."""
        with self._lock:
            stream = self._stream or self._connect()  # raises RigNotRunning when nothing listens
            try:
                write_message(stream, {"cmd": command, **arguments})
                reply = read_message(stream)
            except OSError as error:
                self.close()
                raise RigNotRunning(f"lost the rig at {self.state.path} ({error}); {START_HINT}") from error
            if reply is None:
                self.close()
                raise RigNotRunning(f"the rig at {self.state.path} closed the connection (did it stop?)")
        message, payload = reply
        if "error" in message:
            raise RigError(message["error"])
        return message, payload

    def _connect(self):
        connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        connection.settimeout(self.timeout_s * load_factor())
        try:
            connection.connect(str(self.state.socket))
        except (FileNotFoundError, ConnectionRefusedError) as error:
            connection.close()
            raise RigNotRunning(f"no rig is running on {self.state.path}: {START_HINT}") from error
        self._stream = connection.makefile("rwb")
        self._socket = connection
        return self._stream

    def close(self) -> None:
        if self._socket is not None:
            self._stream.close()
            self._socket.close()
            self._socket = self._stream = None

    # ----- one method per command -------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return self.request("status")[0]

    def truth(self, arm: str) -> dict[str, float]:
        """The arm's true joint values in LeRobot units (degrees; gripper 0-100)."""
        return self.request("truth", arm=arm)[0]["truth"]

    def hand(self, arm: str, targets: dict[str, float], speed_deg_s: float | None = None) -> None:
        """Start moving joints (whose torque is off) towards ``targets``; returns at once."""
        self.request("hand", arm=arm, targets=targets, speed_deg_s=speed_deg_s)

    def move_by_hand(self, arm: str, targets: dict[str, float], timeout_s: float = 10.0,
                     speed_deg_s: float | None = None, tolerance: float = 1e-3) -> dict[str, float]:
        """Move joints by hand and wait until they are there; return the arm's truth then."""
        self.hand(arm, targets, speed_deg_s)
        timeout_s *= load_factor()
        deadline = time.monotonic() + timeout_s
        while True:
            truth = self.truth(arm)
            if all(abs(truth[motor] - value) <= tolerance for motor, value in targets.items()):
                return truth
            if time.monotonic() > deadline:
                raise TimeoutError(f"{arm} did not reach {targets} within {timeout_s:.0f} s; it is at {truth}")
            time.sleep(0.02)

    def frame(self, camera: str = "front", width: int | None = None, height: int | None = None) -> np.ndarray:
        """One ``(height, width, 3)`` RGB frame of the running scene (the rig's default size if omitted)."""
        message, payload = self.request("frame", camera=camera, width=width, height=height)
        # A writable array, as a camera driver returns: torch.from_numpy warns about read-only ones.
        return np.frombuffer(bytearray(payload), dtype=np.uint8).reshape(message["shape"])

    def cue(self, kind: str) -> None:
        """Tell the expert leader that an ``episode`` or a ``reset`` period begins."""
        self.request("cue", kind=kind)

    def leader(self, mode: str) -> None:
        """``expert``: the scripted demonstrator moves the leader; ``hand``: :meth:`hand` does."""
        self.request("leader", mode=mode)

    def unplug(self, arm: str, motor: str) -> None:
        """The motor stops answering on the bus, as with its cable pulled out."""
        self.request("unplug", arm=arm, motor=motor)

    def plug(self, arm: str, motor: str) -> None:
        self.request("plug", arm=arm, motor=motor)

    def scene(self, seed: int | None = None, cube_color: str | None = None) -> dict[str, Any]:
        """Lay out a new scene (the arm goes home); ``seed`` restarts the scene sequence there."""
        return self.request("scene", seed=seed, cube_color=cube_color)[0]

    def shutdown(self) -> None:
        """Stop the rig; it saves the motors' memory first."""
        self.request("shutdown")


class RigProcess:
    """A rig running as a child process of this one; stop it with :meth:`stop` (or ``with``)."""

    def __init__(self, process: subprocess.Popen, state: StateFolder):
        self.process = process
        self.state = state
        self.client = RigClient(state.path)
        self.follower_port = str(state.port_link("follower"))
        self.leader_port = str(state.port_link("leader"))

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the rig answers; fail with the end of its output if it exits or takes too long.

        ``timeout_s`` is for an idle machine: the wait is stretched by the load."""
        timeout_s *= load_factor()
        deadline = time.monotonic() + timeout_s
        while True:
            if self.process.poll() is not None:
                raise RuntimeError(f"the rig exited with status {self.process.returncode}:\n{self.log_tail()}")
            try:
                if self.client.status()["pid"] == self.process.pid:
                    return
            except RigNotRunning:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"the rig did not start within {timeout_s:.0f} s:\n{self.log_tail()}")
            time.sleep(0.1)

    def log_tail(self) -> str:
        lines = self.state.log.read_text(errors="replace").splitlines()
        return "\n".join(lines[-LOG_TAIL_LINES:])

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the rig to shut down (it saves its state); terminate it if it does not within ``timeout_s``
        (stretched by the load)."""
        if self.process.poll() is None:
            try:
                self.client.shutdown()
            except (RigError, RigNotRunning):
                self.process.terminate()
            try:
                self.process.wait(timeout_s * load_factor())
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.client.close()

    def __enter__(self) -> RigProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def start_rig(state_dir: Path | str | None = None, leader: str = "hand",
              extra_args: Sequence[str] = ()) -> RigProcess:
    """Start ``python -m course_lib.sim.rig`` and return once its ports and socket are up.

    Its output goes to ``rig.log`` in the state folder. The rig stops with this interpreter.
    This thread goes back to normal priority first: it is the one that will busy-wait on the rig's
    servo replies, and a real-time one would keep the rig from answering.
    """
    normal_priority()
    state = StateFolder.resolve(state_dir)
    state.path.mkdir(parents=True, exist_ok=True)
    owner = state.running_pid()
    if owner is not None:
        raise RuntimeError(f"a rig (pid {owner}) already runs on {state.path}: use it, or stop it first")
    with open(state.log, "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "course_lib.sim.rig", "--state-dir", str(state.path), "--leader", leader,
             *extra_args],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
    rig = RigProcess(process, state)
    rig.wait_ready(load_settings().ready_timeout_s)
    atexit.register(rig.stop)
    return rig
