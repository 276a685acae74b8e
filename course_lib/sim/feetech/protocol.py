"""Feetech protocol 0 (SCS/STS servos): packet frames, checksums and a stream parser.

Every packet on the wire, in both directions, has the same frame::

    FF FF  id  length  code  params...  checksum

``length`` counts ``code``, the params and the checksum (so it is ``len(params) + 2``), and the
checksum is the inverted low byte of the sum of ``id``, ``length``, ``code`` and the params. From
the host ``code`` is the instruction (PING, READ, ...); from a servo, in a *status packet*, it is
the error byte. Multi-byte register values travel little-endian.

A serial line delivers bytes, not packets: a read may return half a packet, or two and a half,
or line noise. ``FrameParser`` accepts bytes in whatever chunks they come and hands back whole
frames, skipping anything that cannot be the start of one.
"""

from dataclasses import dataclass

from scservo_sdk import (
    BROADCAST_ID,
    INST_ACTION,
    INST_PING,
    INST_READ,
    INST_REG_WRITE,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    INST_WRITE,
)

__all__ = [
    "BROADCAST_ID",
    "ERROR_CHECKSUM",
    "ERROR_INSTRUCTION",
    "INST_ACTION",
    "INST_PING",
    "INST_READ",
    "INST_REG_WRITE",
    "INST_RESET",
    "INST_SYNC_READ",
    "INST_SYNC_WRITE",
    "INST_WRITE",
    "MAX_PARAMS",
    "Frame",
    "FrameParser",
    "InstructionError",
    "checksum",
    "encode_packet",
]

HEADER = b"\xff\xff"

# Restore the factory settings. The Feetech SDK has no constant for it; 6 is its number in
# Dynamixel protocol 1, which Feetech's protocol follows.
INST_RESET = 0x06

# Error bits a servo sets in a status packet. scservo names only the hardware alarms (voltage,
# angle sensor, overheat, over-current, overload: bits 0, 1, 2, 3, 5) and its getRxPacketError
# returns an empty string for these two; LeRobot still treats any non-zero error byte as a failure.
# The simulator uses them as Dynamixel protocol 1 does:
ERROR_CHECKSUM = 0x10  # the packet's checksum did not match: nothing was done
ERROR_INSTRUCTION = 0x40  # unknown instruction, wrong parameters, or an address the table refuses

# The length byte of a real packet is at least 2 (code + checksum). scservo refuses to parse
# anything longer than 250, so neither side ever sends more.
MIN_LENGTH = 2
MAX_LENGTH = 250
MAX_PARAMS = MAX_LENGTH - 2


class InstructionError(ValueError):
    """A servo cannot carry out an instruction; it answers with ``ERROR_INSTRUCTION``."""


@dataclass(frozen=True)
class Frame:
    """One packet as received.

    ``code`` is the instruction in a host's packet and the error byte in a servo's status packet.
    A frame whose checksum failed is still returned (``checksum_ok=False``) so that the servo it
    names can say so, as real servos do.
    """

    motor_id: int
    code: int
    params: bytes
    checksum_ok: bool = True


def checksum(body: bytes) -> int:
    """The checksum of a frame's ``id, length, code, params`` bytes."""
    return ~sum(body) & 0xFF


def encode_packet(motor_id: int, code: int, params: bytes = b"") -> bytes:
    """Frame an instruction (``code`` = instruction) or a status reply (``code`` = error byte)."""
    if len(params) > MAX_PARAMS:
        raise ValueError(f"{len(params)} parameter bytes do not fit in one packet (max {MAX_PARAMS})")
    body = bytes([motor_id, len(params) + 2, code]) + bytes(params)
    return HEADER + body + bytes([checksum(body)])


class FrameParser:
    """Turns a byte stream, fed in arbitrary chunks, into frames.

    Bytes before a ``FF FF`` header are dropped. A header followed by something that cannot
    begin a packet (id ``FF``, a length outside 2..250) is skipped one byte at a time, so the
    parser finds the next real packet even inside garbage.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Frame]:
        """Add received bytes; return every frame that is now complete."""
        self._buffer += data
        frames = []
        while (frame := self._next_frame()) is not None:
            frames.append(frame)
        return frames

    def reset(self) -> None:
        """Forget a half-received packet (a real servo does so when the line goes quiet)."""
        self._buffer.clear()

    def _next_frame(self) -> Frame | None:
        while True:
            start = self._buffer.find(HEADER)
            if start < 0:
                self._drop_all_but_a_trailing_ff()
                return None
            del self._buffer[:start]
            if len(self._buffer) < 4:
                return None
            motor_id, length = self._buffer[2], self._buffer[3]
            if motor_id == 0xFF or not MIN_LENGTH <= length <= MAX_LENGTH:
                del self._buffer[0]
                continue
            end = 4 + length
            if len(self._buffer) < end:
                return None
            packet = bytes(self._buffer[:end])
            del self._buffer[:end]
            return Frame(motor_id, packet[4], packet[5:-1], packet[-1] == checksum(packet[2:-1]))

    def _drop_all_but_a_trailing_ff(self) -> None:
        """With no header in the buffer, only a last ``FF`` can still become one."""
        keep = 1 if self._buffer.endswith(b"\xff") else 0
        del self._buffer[: len(self._buffer) - keep]
