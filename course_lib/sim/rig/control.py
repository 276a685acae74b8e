"""The rig's control socket: ``rig.sock`` in the state folder, one JSON line per request and reply.

Commands (``[optional]`` arguments), as :class:`course_lib.sim.rig.RigClient` sends them:

=========================================  ===============================================================
``status``                                 pid, ports, leader mode, scene, torque and unplugged motors
``truth arm``                              the arm's true joint values in LeRobot units (ground truth)
``hand arm targets [speed_deg_s]``         move joints whose torque is off towards ``targets`` by hand
``frame [camera] [width] [height]``        one camera frame: ``height*width*3`` RGB bytes after the reply
``cue kind``                               ``episode`` or ``reset``: lerobot-record's announcements
``leader mode``                            ``expert`` or ``hand``: who moves the leader arm
``unplug arm motor`` / ``plug arm motor``  pull a motor's cable out of the bus, or plug it back in
``scene [seed] [cube_color]``              lay out a new scene (a seed restarts the scene sequence)
``shutdown``                               stop the rig (the motors' memory is saved)
=========================================  ===============================================================

A wrong request is answered ``{"error": "..."}``; it never stops the rig.
"""

from __future__ import annotations

import os
import socketserver
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from course_lib.sim.feetech import SimServo
from course_lib.sim.rig.arms import Arm
from course_lib.sim.rig.protocol import read_message, write_message
from course_lib.sim.units import MOTOR_NAMES

if TYPE_CHECKING:
    import numpy as np

    from course_lib.sim.rig.expert_leader import ExpertLeader, RigScene
    from course_lib.sim.rig.settings import RigSettings

MAX_SOCKET_PATH_BYTES = 107  # sockaddr_un holds 108 bytes, the last one a NUL

Reply = dict[str, Any] | tuple[dict[str, Any], bytes]


class Renderer(Protocol):
    """Draws one ``(height, width, 3)`` frame of ``camera`` as the scene is now (``server.SnapshotRenderer``)."""

    def render(self, camera: str, height: int, width: int) -> np.ndarray: ...


class RunningRig(Protocol):
    """What the commands read and change on the rig; :class:`course_lib.sim.rig.server.Rig` is the one there is.

    Named here rather than imported: the server imports this module to serve its socket, so the socket
    must not import the server back (an import circle).
    """

    lock: threading.Lock
    stopping: threading.Event
    settings: RigSettings
    renderer: Renderer
    scene: RigScene
    expert: ExpertLeader
    arms: dict[str, Arm]
    servos: dict[str, list[SimServo]]

    def status(self) -> dict[str, Any]: ...

    def set_leader_mode(self, mode: str) -> None: ...


class Commands:
    """What each command does to the rig; every method's keyword arguments are the request's fields."""

    def __init__(self, rig: RunningRig):
        self.rig = rig
        self.table: dict[str, Callable[..., Reply]] = {
            "status": self.status, "truth": self.truth, "hand": self.hand, "frame": self.frame,
            "cue": self.cue, "leader": self.leader, "unplug": self.unplug, "plug": self.plug,
            "scene": self.scene, "shutdown": self.shutdown,
        }

    def answer(self, request: dict[str, Any]) -> tuple[dict[str, Any], bytes]:
        """Run one request; any failure becomes an ``error`` reply naming it."""
        arguments = dict(request)
        name = arguments.pop("cmd", None)
        if name not in self.table:
            return {"error": f"unknown command {name!r}; commands: {', '.join(self.table)}"}, b""
        try:
            reply = self.table[name](**arguments)
        except Exception as error:  # a bad request, or a bug: reported, and the rig keeps running
            return {"error": f"{name}: {error}" if str(error) else f"{name}: {type(error).__name__}"}, b""
        return reply if isinstance(reply, tuple) else (reply, b"")

    def status(self) -> Reply:
        return self.rig.status()

    def truth(self, arm: str) -> Reply:
        with self.rig.lock:
            return {"truth": self._arm(arm).truth()}

    def hand(self, arm: str, targets: dict[str, float], speed_deg_s: float | None = None) -> Reply:
        if speed_deg_s is not None and not speed_deg_s > 0:
            raise ValueError(f"speed_deg_s must be positive, got {speed_deg_s}")
        with self.rig.lock:
            if arm == "leader" and self.rig.expert.active:
                raise ValueError("the expert moves the leader now: switch it to the hand first (command: leader hand)")
            self._arm(arm).move_by_hand({motor: float(value) for motor, value in targets.items()}, speed_deg_s)
        return {}

    def frame(self, camera: str | None = None, width: int | None = None, height: int | None = None) -> Reply:
        settings = self.rig.settings
        image = self.rig.renderer.render(
            camera or settings.camera_name, height or settings.camera_height, width or settings.camera_width
        )
        return {"shape": list(image.shape)}, image.tobytes()

    def cue(self, kind: str) -> Reply:
        with self.rig.lock:
            self.rig.expert.cue(kind)
            return {"leader": "expert" if self.rig.expert.active else "hand"}

    def leader(self, mode: str) -> Reply:
        self.rig.set_leader_mode(mode)
        return {}

    def unplug(self, arm: str, motor: str) -> Reply:
        self._servo(arm, motor).unplugged = True
        return {}

    def plug(self, arm: str, motor: str) -> Reply:
        self._servo(arm, motor).unplugged = False
        return {}

    def scene(self, seed: int | None = None, cube_color: str | None = None) -> Reply:
        with self.rig.lock:
            self.rig.scene.new_scene(seed, cube_color)
            scene = self.rig.scene
            return {"seed": scene.seed, "scenes": scene.scenes, "cube_color": scene.cube_color}

    def shutdown(self) -> Reply:
        self.rig.stopping.set()
        return {}

    def _arm(self, name: str) -> Arm:
        if name not in self.rig.arms:
            raise ValueError(f"unknown arm {name!r}; arms: {', '.join(self.rig.arms)}")
        return self.rig.arms[name]

    def _servo(self, arm: str, motor: str) -> SimServo:
        self._arm(arm)
        if motor not in MOTOR_NAMES:
            raise ValueError(f"unknown motor {motor!r}; motors: {', '.join(MOTOR_NAMES)}")
        return self.rig.servos[arm][MOTOR_NAMES.index(motor)]


class _Connection(socketserver.StreamRequestHandler):
    """One client: requests answered in order until it hangs up."""

    server: ControlServer

    def handle(self) -> None:
        while True:
            try:
                message = read_message(self.rfile)
            except ConnectionError:
                return
            except ValueError as error:  # not JSON, not an object: say so and read on
                reply, payload = {"error": f"bad request: {error}"}, b""
            else:
                if message is None:
                    return
                reply, payload = self.server.commands.answer(message[0])
            try:
                write_message(self.wfile, reply, payload)
            except OSError:  # the client left without waiting for its answer
                return


class ControlServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    """Serves the control socket on background threads, one per connection."""

    daemon_threads = True  # a client that never hangs up must not keep the rig from exiting

    def __init__(self, path: Path, rig: RunningRig):
        if len(os.fsencode(path)) > MAX_SOCKET_PATH_BYTES:
            raise ValueError(
                f"the control socket's path {path} is longer than a Unix socket allows "
                f"({MAX_SOCKET_PATH_BYTES} bytes): use a shorter --state-dir"
            )
        path.unlink(missing_ok=True)  # left by a rig that was killed: the state folder's lock says none runs now
        super().__init__(str(path), _Connection, bind_and_activate=False)
        self.server_bind()
        os.chmod(path, 0o600)  # before listen(): only the rig's user may drive the arm, whatever the umask allowed
        self.server_activate()
        self.path = path
        self.commands = Commands(rig)
        self._thread = threading.Thread(target=self.serve_forever, name="rig-control", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.shutdown()
        self.server_close()
        self.path.unlink(missing_ok=True)
