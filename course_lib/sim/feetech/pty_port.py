"""A virtual serial port (a pseudo-terminal) with a ``SimBus`` on the far end.

A pty is a pair of file descriptors that behave like the two ends of a serial cable: whatever
is written to one can be read from the other. LeRobot opens the *slave* end by its path
(``/dev/pts/N``), exactly as it opens ``/dev/ttyACM0`` for a real arm; a thread here reads the
*master* end, hands the bytes to the bus and writes the replies back.

Three details make it behave like a cable rather than a terminal:

* the slave is put in raw mode, or the terminal layer would echo, translate and buffer bytes
  by line, and replies would never arrive intact;
* the slave stays open here, or the master reads fail as soon as LeRobot closes the port (it
  does so at every baud-rate change);
* the speed LeRobot sets on the slave is read before each answer, so a servo set to another
  baud rate stays silent, as it would on hardware.

And one makes a late answer harmless. A real servo answers within a millisecond; this thread
answers when the CPU lets it, sometimes after LeRobot has stopped waiting (50 ms). The Feetech
driver never discards what is left in its input (scservo's ``clearPort`` only drains its output)
and takes any well-formed reply from the right motor ID, so a late reply would be read as the
answer to that motor's *next* request: another register's value, silently. So the port answers
a packet only while its host can still be waiting for it: within the host's *reply window* of the
earliest moment the packet could have arrived, and only the last packet of those that came
together (a host that sent another one has given up on the first). A host that waits longer than
LeRobot says so in the port's ``VTIME`` setting (:func:`announce_reply_window`); tenths of a
second, as a serial read timeout, which nothing else reads on a non-blocking port.
"""

import fcntl
import os
import select
import struct
import sys
import termios
import threading
import time
import tty
from pathlib import Path

from course_lib.sim.feetech.bus import SimBus

# How long the line may be quiet before a half-received packet is dropped; also how often the
# serving thread checks whether it should stop, and so how much a packet's age may be overestimated.
IDLE_S = 0.005
READ_SIZE = 4096  # far above a request; a read that fills it may have left more behind

LEROBOT_REPLY_WINDOW_S = 0.050
"""How long LeRobot's Feetech driver waits for a reply (plus the packet's transfer time, ignored here)."""
REPLY_MARGIN_S = 0.010
"""A reply this close to the end of its window is not sent: the host might check its clock before reading it."""
MAX_VTIME = 255  # VTIME is one byte of tenths of a second

SIMULATED_REPLY_WAIT_MS = 1000.0
"""Extra time :func:`wait_longer_for_replies` gives LeRobot to wait for a simulated servo's reply."""

# Linux's TCGETS2 ioctl fills a ``struct termios2``, whose c_ospeed is the exact speed in baud
# even for rates with no Bxxx constant (250000, 128000). c_ospeed sits at byte 40 of 44.
_TCGETS2 = 0x802C542A
_TERMIOS2_SIZE = 44
_OSPEED_OFFSET = 40


def line_speed(fd: int) -> int | None:
    """The baud rate the port's user set on this terminal, or ``None`` where it cannot be told."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        termios2 = fcntl.ioctl(fd, _TCGETS2, bytes(_TERMIOS2_SIZE))
    except OSError:
        return None
    return struct.unpack_from("I", termios2, _OSPEED_OFFSET)[0]


def reply_window_s(fd: int) -> float:
    """How long the port's user waits for a reply: what its ``VTIME`` announces, else LeRobot's own wait."""
    vtime = termios.tcgetattr(fd)[6][termios.VTIME]
    return vtime / 10 if vtime else LEROBOT_REPLY_WINDOW_S


def announce_reply_window(fd: int, window_s: float) -> None:
    """Tell the serving end that this host waits ``window_s`` for each reply (rounded down to tenths)."""
    attributes = termios.tcgetattr(fd)
    vtime = min(int(window_s * 10), MAX_VTIME)
    if attributes[6][termios.VTIME] != vtime:
        attributes[6][termios.VTIME] = vtime
        termios.tcsetattr(fd, termios.TCSANOW, attributes)


def prepare_for_reply(handler, window_s: float) -> None:
    """Before a request from scservo's ``handler``: drop any reply that came too late for an earlier
    one (it would be taken for this one's), and announce how long this host will wait."""
    handler.ser.reset_input_buffer()
    announce_reply_window(handler.ser.fd, window_s)


def _readable(fd: int, timeout_s: float) -> bool:
    return bool(select.select([fd], [], [], timeout_s)[0])


class PtyPort:
    """Serves ``bus`` on a new pseudo-terminal; ``path`` is what to give LeRobot as ``port``.

    ``link``, if given, is made a symlink to that path (a stable name such as
    ``workspace/so100_follower`` for a path that changes at every start).
    """

    def __init__(self, bus: SimBus, link: Path | None = None) -> None:
        self.bus = bus
        self.link = Path(link) if link is not None else None
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    @property
    def path(self) -> str:
        if self._slave is None:
            raise RuntimeError("the port is not started")
        return os.ttyname(self._slave)

    def start(self) -> "PtyPort":
        if self._thread is not None:
            raise RuntimeError(f"already serving {self.path}")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)  # a reply nobody reads is dropped, never blocks
        if self.link is not None:
            self.link.unlink(missing_ok=True)
            self.link.symlink_to(self.path)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name=f"sim-bus {self.path}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join()
        if self.link is not None and self.link.is_symlink() and os.readlink(self.link) == self.path:
            self.link.unlink()
        os.close(self._master)
        os.close(self._slave)
        self._master = self._slave = self._thread = None

    def __enter__(self) -> "PtyPort":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _serve(self) -> None:
        quiet_since = time.monotonic()  # the line held nothing unread then: no packet is older
        while not self._stopping.is_set():
            waiting_from = time.monotonic()
            if not _readable(self._master, IDLE_S):
                self.bus.drop_partial_packet()
                quiet_since = waiting_from + IDLE_S  # select() waited at least that long, and nothing came
                continue
            reading_from = time.monotonic()
            data = os.read(self._master, READ_SIZE)
            replies = self.bus.replies(data, baudrate=line_speed(self._slave))
            if replies and replies[-1] and self._still_awaited(quiet_since):
                self._send(replies[-1])
            if len(data) < READ_SIZE:
                quiet_since = reading_from

    def _still_awaited(self, quiet_since: float) -> bool:
        """Whether the host still waits for the reply to a packet that came after ``quiet_since``.

        Not when the window has (nearly) passed, however early in it the packet came; not when the
        host has sent something else since: it gave up on this reply.
        """
        age_s = time.monotonic() - quiet_since
        return age_s < reply_window_s(self._slave) - REPLY_MARGIN_S and not _readable(self._master, 0)

    def _send(self, reply: bytes) -> None:
        while reply:
            try:
                written = os.write(self._master, reply)
            except BlockingIOError:
                return
            reply = reply[written:]


def wait_longer_for_replies(bus, extra_ms: float = SIMULATED_REPLY_WAIT_MS):
    """Let LeRobot's ``bus`` (a ``FeetechMotorsBus``) wait ``extra_ms`` longer for each reply; return ``bus``.

    LeRobot waits about 50 ms for a servo to answer, plenty for a real STS3215, which answers from its
    own microcontroller within a millisecond. A :class:`PtyPort` in the same Python process answers
    from a thread that shares the CPU (and the interpreter lock) with LeRobot and everything else the
    process runs; on a busy machine it is sometimes later than 50 ms, and LeRobot then reports "There
    is no status packet!" or a motor missing that is there. Use this only for a bus on a simulated
    port: on hardware a late reply is a real fault (a loose cable, a wrong baud rate) to be reported.
    Before each request the bus also drops a reply that came too late for an earlier one and tells
    the port how long it waits (:func:`prepare_for_reply`), so the port answers within that time or
    not at all. ``course_lib.sim.rig`` does the same for every LeRobot bus on a rig's ports.
    """
    handler = bus.port_handler
    lerobot_timeout = handler.setPacketTimeout  # LeRobot's own fix of the SDK's formula, kept
    clear_port = handler.clearPort

    def set_packet_timeout(packet_length: int) -> None:
        lerobot_timeout(packet_length)
        handler.packet_timeout += extra_ms

    def prepare_request() -> None:
        clear_port()
        prepare_for_reply(handler, LEROBOT_REPLY_WINDOW_S + extra_ms / 1000)

    handler.setPacketTimeout = set_packet_timeout
    handler.clearPort = prepare_request
    return bus
