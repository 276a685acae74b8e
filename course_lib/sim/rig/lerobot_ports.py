"""LeRobot's Feetech driver on a rig's ports: no late reply taken for another, a longer wait, a clear error.

LeRobot's commands (``lerobot-teleoperate --robot.port=<state folder>/follower.port``) reach the rig
through scservo's ``PortHandler``, written for servos that answer within a millisecond on a cable
that stays plugged in. On a rig's pseudo-terminal neither holds, so :func:`install` teaches every
``PortHandler`` of this process three things, on a rig's ports only (a real arm's port is driven
exactly as LeRobot drives it):

* before each request, drop whatever reply is still in the input: one that came after LeRobot had
  stopped waiting would otherwise be read as the answer to the next request, another register's
  value; and tell the rig how long this process waits
  (:func:`course_lib.sim.feetech.pty_port.prepare_for_reply`), so that it answers within that time
  or not at all;
* wait :data:`REPLY_WINDOW_S`, stretched by the machine's load, rather than LeRobot's 50 ms: the rig
  answers when the CPU lets it;
* once the rig has stopped (its pseudo-terminal hangs up), raise :class:`RigNotRunning`, which names
  the fix, instead of pyserial's ``termios.error: (5, 'Input/output error')``: LeRobot's clean-up
  (``disconnect`` in a ``finally``) would raise that last, over the course's own error.

Importing ``course_lib.sim.rig`` installs it. LeRobot's commands import it through plugin discovery
(the ``so100_rig`` camera's plugin), so ``lerobot-calibrate``, ``-teleoperate`` and ``-record`` have it.
"""

from __future__ import annotations

import os
import termios
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from course_lib.sim.rig.client import RigNotRunning
from course_lib.sim.rig.settings import ARMS, START_HINT, StateFolder, load_factor

REPLY_WINDOW_S = 0.5
"""How long a LeRobot bus waits for each reply of a rig, on an idle machine (LeRobot's own: 50 ms)."""


def is_rig_port(port_name: str) -> bool:
    """A rig's stable link (``<state folder>/follower.port``), or the pseudo-terminal that the workspace
    rig's links name (the ``/dev/pts/N`` it prints)."""
    path = Path(port_name)
    folder = StateFolder(path.parent)
    if path.is_symlink() and folder.lock.exists() and path in [folder.port_link(arm) for arm in ARMS]:
        return True
    workspace_rig = StateFolder.resolve()
    return any(link.is_symlink() and os.path.realpath(link) == os.path.realpath(path)
               for link in map(workspace_rig.port_link, ARMS))


def _serves_rig(handler) -> bool:
    """Whether ``handler``'s open port is a rig's; decided once per opening (LeRobot reopens it to change
    speed), when it opens: a rig that stops cleanly removes its links."""
    cached = getattr(handler, "_course_rig_port", None)
    if cached is None or cached[0] is not handler.ser:
        cached = handler._course_rig_port = (handler.ser, is_rig_port(handler.port_name))
    return cached[1]


@contextmanager
def _stopped_rig_named(handler) -> Iterator[None]:
    """A hung-up pseudo-terminal means the rig stopped: say so, and how to go on."""
    try:
        yield
    except (OSError, termios.error) as error:
        reason = error.args[-1] if isinstance(error, termios.error) else error  # its args: (errno, text)
        raise RigNotRunning(f"the rig serving {handler.port_name} has stopped ({reason}): {START_HINT}, "
                            f"then run this command again") from error


def install() -> None:
    """Wrap scservo's ``PortHandler`` for rig ports (see the module's docstring); once per process."""
    from scservo_sdk import PortHandler

    if getattr(PortHandler, "knows_rigs", False):
        return
    setup, clear, read, write, timed_out = (PortHandler.setupPort, PortHandler.clearPort, PortHandler.readPort,
                                            PortHandler.writePort, PortHandler.isPacketTimeout)

    def setup_port(self, cflag_baud) -> bool:
        opened = setup(self, cflag_baud)
        _serves_rig(self)
        return opened

    def clear_port(self) -> None:  # scservo calls it before every request
        if not _serves_rig(self):
            return clear(self)
        # Imported here: the simulated bus imports LeRobot's tables (seconds), which a camera plugin need not pay.
        from course_lib.sim.feetech.pty_port import LEROBOT_REPLY_WINDOW_S, prepare_for_reply

        with _stopped_rig_named(self):
            clear(self)
            window_s = REPLY_WINDOW_S * load_factor()
            prepare_for_reply(self, window_s)
        self.course_extra_wait_ms = (window_s - LEROBOT_REPLY_WINDOW_S) * 1000

    def read_port(self, length: int) -> bytes:
        if not _serves_rig(self):
            return read(self, length)
        with _stopped_rig_named(self):
            return read(self, length)

    def write_port(self, packet) -> int:
        if not _serves_rig(self):
            return write(self, packet)
        with _stopped_rig_named(self):
            return write(self, packet)

    def is_packet_timeout(self) -> bool:
        if _serves_rig(self) and self.getTimeSinceStart() <= self.packet_timeout + self.course_extra_wait_ms:
            return False
        return timed_out(self)

    PortHandler.setupPort, PortHandler.clearPort = setup_port, clear_port
    PortHandler.readPort, PortHandler.writePort, PortHandler.isPacketTimeout = read_port, write_port, is_packet_timeout
    PortHandler.knows_rigs = True
