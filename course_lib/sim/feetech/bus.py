"""A daisy chain of simulated servos answering Feetech protocol 0, as the real SO-100 bus does.

All servos share one wire: every packet reaches every servo, and only the one whose ID it names
(or all of them, for the broadcast ID 0xFE) acts on it. ``SimBus.handle`` is that wire without
the serial port: bytes from the host in, the servos' replies out. ``PtyPort`` puts it behind a
virtual serial port for LeRobot.
"""

import json
import threading
from collections.abc import Callable
from pathlib import Path

from course_lib.sim.feetech.protocol import (
    BROADCAST_ID,
    ERROR_CHECKSUM,
    ERROR_INSTRUCTION,
    INST_ACTION,
    INST_PING,
    INST_READ,
    INST_REG_WRITE,
    INST_RESET,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    INST_WRITE,
    MAX_PARAMS,
    Frame,
    FrameParser,
    InstructionError,
    encode_packet,
)
from course_lib.sim.feetech.servo import SimServo

STATE_MODEL = "sts3215"


def _expect(params: bytes, count: int) -> bytes:
    if len(params) != count:
        raise InstructionError(f"expected {count} parameter bytes, got {len(params)}")
    return params


def _expect_address_and_data(params: bytes) -> tuple[int, bytes]:
    if len(params) < 2:
        raise InstructionError("a write needs an address and at least one data byte")
    return params[0], params[1:]


def _ping(servo: SimServo, params: bytes) -> bytes:
    _expect(params, 0)
    return b""


def _read(servo: SimServo, params: bytes) -> bytes:
    address, length = _expect(params, 2)
    return servo.read(address, length)


def _write(servo: SimServo, params: bytes) -> bytes:
    servo.write(*_expect_address_and_data(params))
    return b""


def _reg_write(servo: SimServo, params: bytes) -> bytes:
    servo.reg_write(*_expect_address_and_data(params))
    return b""


def _action(servo: SimServo, params: bytes) -> bytes:
    _expect(params, 0)
    servo.action()
    return b""


def _reset(servo: SimServo, params: bytes) -> bytes:
    _expect(params, 0)
    servo.factory_reset()
    return b""


# What a servo does with each instruction addressed to it; the result is its reply's parameters.
INSTRUCTIONS: dict[int, Callable[[SimServo, bytes], bytes]] = {
    INST_PING: _ping,
    INST_READ: _read,
    INST_WRITE: _write,
    INST_REG_WRITE: _reg_write,
    INST_ACTION: _action,
    INST_RESET: _reset,
}


def _refusal_params(frame: Frame) -> bytes:
    """A refused READ still carries the bytes asked for (zeros).

    scservo slices a READ's reply by the length it requested: a short reply would make it raise
    IndexError instead of reporting the error bit.
    """
    if frame.code == INST_READ and len(frame.params) == 2:
        return bytes(min(frame.params[1], MAX_PARAMS))
    return b""


def _carry_out(servo: SimServo, frame: Frame) -> tuple[int, bytes]:
    """Have one servo execute a packet; returns its reply's error byte and parameters."""
    if not frame.checksum_ok:
        return ERROR_CHECKSUM, b""
    instruction = INSTRUCTIONS.get(frame.code)
    try:
        if instruction is None:
            raise InstructionError(f"unknown instruction {frame.code:#04x}")
        return 0, instruction(servo, frame.params)
    except InstructionError:
        return ERROR_INSTRUCTION, _refusal_params(frame)


class SimBus:
    """Servos on one wire. ``handle`` is thread-safe: the port's thread and a notebook may share it.

    ``on_persist(bus)`` is called whenever a servo's flash changed (an EEPROM write while
    unlocked), e.g. ``on_persist=lambda bus: bus.save_state(path)`` keeps a rig's state on disk.
    """

    def __init__(
        self, servos: list[SimServo], on_persist: Callable[["SimBus"], None] | None = None
    ) -> None:
        self.servos = list(servos)
        self.on_persist = on_persist
        self._parser = FrameParser()
        self._lock = threading.RLock()

    def handle(self, data: bytes, baudrate: int | None = None) -> bytes:
        """Feed bytes the host sent; return the bytes the servos send back.

        ``baudrate`` is the line's speed: a servo set to another speed hears only noise and stays
        silent, as on hardware. ``None`` skips that check.
        """
        return b"".join(self.replies(data, baudrate))

    def replies(self, data: bytes, baudrate: int | None = None) -> list[bytes]:
        """Like :meth:`handle`, but the replies to each packet completed by ``data`` apart, in order.

        A port that knows its host waits for one reply at a time answers only the last packet
        (``PtyPort``); every packet is still carried out, as on a wire.
        """
        with self._lock:
            listening = [
                servo
                for servo in self.servos
                if not servo.unplugged and baudrate in (None, servo.baudrate)
            ]
            replies = [self._dispatch(frame, listening) for frame in self._parser.feed(data)]
            self._report_flash_writes()
        return replies

    def drop_partial_packet(self) -> None:
        """The line went quiet: forget a half-received packet, as a servo's UART does."""
        with self._lock:
            self._parser.reset()

    def save_state(self, path: Path) -> None:
        """Write what survives a power cycle, one entry per servo in chain order ("1" = first).

        Entries are keyed by place on the chain, not by ID: setup-motors changes IDs, and new
        servos all share ID 1. Each servo's ID is in its ``eeprom``.
        """
        with self._lock:
            motors = {str(place): servo.snapshot() for place, servo in enumerate(self.servos, start=1)}
        path = Path(path)
        partial = path.with_name(path.name + ".partial")
        partial.write_text(json.dumps({"model": STATE_MODEL, "motors": motors}, indent=2) + "\n")
        partial.replace(path)  # never leave a half-written state behind

    def load_state(self, path: Path) -> None:
        """Power the rig up again from ``save_state``: same mounting, same flash, RAM at factory."""
        state = json.loads(Path(path).read_text())
        if state.get("model") != STATE_MODEL or len(state.get("motors", {})) != len(self.servos):
            raise ValueError(f"{path} does not describe {len(self.servos)} {STATE_MODEL} servos")
        with self._lock:
            for place, servo in enumerate(self.servos, start=1):
                servo.restore(state["motors"][str(place)])
            self._parser.reset()

    def _dispatch(self, frame: Frame, listening: list[SimServo]) -> bytes:
        if frame.checksum_ok and frame.code == INST_SYNC_READ:
            return self._sync_read(frame.params, listening)
        if frame.checksum_ok and frame.code == INST_SYNC_WRITE:
            self._sync_write(frame.params, listening)
            return b""
        if frame.checksum_ok and frame.code == INST_PING and frame.motor_id == BROADCAST_ID:
            return self._broadcast_ping(listening)
        return self._deliver(frame, listening)

    def _deliver(self, frame: Frame, listening: list[SimServo]) -> bytes:
        """Every servo the packet names executes it; only a packet to one ID gets answers."""
        replies = []
        for servo in _named(frame.motor_id, listening):
            error, params = _carry_out(servo, frame)
            if frame.motor_id != BROADCAST_ID and servo.replies_to(frame.code):
                # The packet's ID, not the servo's: after an ID write the host still awaits the old one.
                replies.append(encode_packet(frame.motor_id, error, params))
        return b"".join(replies)

    def _broadcast_ping(self, listening: list[SimServo]) -> bytes:
        return b"".join(encode_packet(s.motor_id, 0) for s in sorted(listening, key=lambda s: s.motor_id))

    def _sync_read(self, params: bytes, listening: list[SimServo]) -> bytes:
        """``address, length, id1, id2, ...``: each listed servo answers as to a READ, in list order."""
        if len(params) < 2:
            return b""  # nobody can tell it was asked
        read = params[:2]
        return b"".join(self._deliver(Frame(motor_id, INST_READ, read), listening) for motor_id in params[2:])

    def _sync_write(self, params: bytes, listening: list[SimServo]) -> None:
        """``address, length`` then ``id, data...`` per servo; nobody answers, refusals are silent."""
        if len(params) < 2 or params[1] == 0 or (len(params) - 2) % (params[1] + 1):
            return
        address, length = params[0], params[1]
        for start in range(2, len(params), length + 1):
            motor_id, data = params[start], params[start + 1 : start + 1 + length]
            for servo in _named(motor_id, listening):
                _carry_out(servo, Frame(motor_id, INST_WRITE, bytes([address]) + data))

    def _report_flash_writes(self) -> None:
        changed = [servo for servo in self.servos if servo.flash_changed]
        for servo in changed:
            servo.flash_changed = False
        if changed and self.on_persist is not None:
            self.on_persist(self)


def _named(motor_id: int, listening: list[SimServo]) -> list[SimServo]:
    """The servos a packet's ID addresses: all of them for the broadcast ID.

    Servos sharing an ID all act and all answer; on a real wire their replies would collide.
    """
    if motor_id == BROADCAST_ID:
        return listening
    return [servo for servo in listening if servo.motor_id == motor_id]
