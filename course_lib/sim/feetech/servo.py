"""One simulated STS3215 servo: its registers, and how they read and move a shaft.

The servo knows nothing of joints or calibration. Its magnetic encoder sees where the output
shaft is, as a raw count of 4096 ticks per turn; where tick 0 lands on the arm depends on how the
servo was mounted (``mount_offset``), which is why an uncalibrated arm reads nonsense. LeRobot's
calibration writes ``Homing_Offset`` so that ``Present_Position = raw - Homing_Offset`` reads
2047 in the middle of the joint's travel, and position limits that the firmware enforces.
"""

from typing import Protocol

from lerobot.motors.encoding_utils import decode_sign_magnitude, encode_sign_magnitude
from lerobot.motors.feetech.tables import MODEL_RESOLUTION

from course_lib.sim.feetech.control_table import (
    BAUDRATE_BY_CODE,
    EEPROM_REGISTERS,
    SIGN_BITS,
    ControlTable,
    factory_values,
)
from course_lib.sim.feetech.protocol import INST_PING, INST_READ

TICKS_PER_TURN = MODEL_RESOLUTION["sts3215"]
HALF_TURN = TICKS_PER_TURN // 2
# Phase bit 4 set: positions are not wrapped into one turn (they can go negative). LeRobot's
# configure_motors clears it; the factory value has it clear.
PHASE_UNWRAPPED = 0x10
# How far (ticks) the shaft may be from its goal while torque is on and Moving still reads 0.
MOVING_TOLERANCE = 2


class Shaft(Protocol):
    """The servo's output shaft as the simulated arm exposes it (called from the bus thread)."""

    def angle_deg(self) -> float:
        """Where the shaft is now, in degrees; 0 is where the encoder reads ``mount_offset``."""
        ...

    def drive(self, goal_deg: float | None) -> None:
        """Torque on: hold or track ``goal_deg``. ``None``: torque off, a hand may move the shaft."""
        ...


def degrees_to_ticks(degrees: float) -> int:
    return round(degrees * TICKS_PER_TURN / 360)


def ticks_to_degrees(ticks: int) -> float:
    return ticks * 360 / TICKS_PER_TURN


def wrap_half_turn(ticks: int) -> int:
    """The same shaft angle, as ticks in [-2048, 2048)."""
    return (ticks + HALF_TURN) % TICKS_PER_TURN - HALF_TURN


class SimServo:
    """An STS3215 on the bus: it answers for one ID and drives one ``Shaft``.

    ``registers`` overrides factory values by name, as raw register contents (Homing_Offset in
    sign-magnitude, as on the wire). ``flash`` is what the servo's EEPROM would still hold after a
    power cycle: EEPROM writes take effect at once but reach flash only while ``Lock`` is 0, as
    on the real servo (LeRobot's ``enable_torque`` sets Lock to 1, ``disable_torque`` back to 0).
    """

    def __init__(
        self, motor_id: int, shaft: Shaft, mount_offset: int, registers: dict[str, int] | None = None
    ) -> None:
        self.shaft = shaft
        self.unplugged = False  # True: a loose cable, the servo never hears or answers anything
        self._power_on(mount_offset, {**factory_values(), **(registers or {}), "ID": motor_id})

    @property
    def motor_id(self) -> int:
        return self.table.get("ID")

    @property
    def baudrate(self) -> int:
        return BAUDRATE_BY_CODE[self.table.get("Baud_Rate")]

    @property
    def torque_enabled(self) -> bool:
        return self.table.get("Torque_Enable") != 0

    def replies_to(self, instruction: int) -> bool:
        """Response_Status_Level 0: answer only PING and READ; 1 (factory): answer everything."""
        return instruction in (INST_PING, INST_READ) or self.table.get("Response_Status_Level") >= 1

    # --- Instructions (the bus has checked the packet; these raise InstructionError to refuse)

    def read(self, address: int, length: int) -> bytes:
        self._sample_shaft()
        return self.table.read(address, length)

    def write(self, address: int, data: bytes) -> None:
        self._sample_shaft()
        touched = self.table.write(address, data)
        self._react_to(touched)

    def reg_write(self, address: int, data: bytes) -> None:
        """Hold a write until ACTION, so that several servos can start moving at the same instant."""
        self.table.check_write(address, data)
        self._registered_write = (address, bytes(data))

    def action(self) -> None:
        if self._registered_write is not None:
            address, data = self._registered_write
            self._registered_write = None
            self.write(address, data)

    def factory_reset(self) -> None:
        """Every register back to its factory value, in RAM and flash, except the ID."""
        self._power_on(self.mount_offset, {**factory_values(), "ID": self.motor_id})
        self.flash_changed = True

    # --- Persistence: what survives a power cycle

    def snapshot(self) -> dict:
        """The physical servo: how it is mounted and what its flash holds."""
        return {"mount_offset": self.mount_offset, "eeprom": dict(self.flash)}

    def restore(self, snapshot: dict) -> None:
        """Power the servo up again from a ``snapshot()``: EEPROM from flash, RAM from factory."""
        self._power_on(snapshot["mount_offset"], {**factory_values(), **snapshot["eeprom"]})

    # --- Internals

    def _power_on(self, mount_offset: int, values: dict[str, int]) -> None:
        self.mount_offset = mount_offset % TICKS_PER_TURN
        self.table = ControlTable(values)
        self.flash = self.table.values(EEPROM_REGISTERS)
        self.flash_changed = False
        self._registered_write: tuple[int, bytes] | None = None
        self.shaft.drive(None)  # a servo powers up limp

    def _signed(self, name: str) -> int:
        return decode_sign_magnitude(self.table.get(name), SIGN_BITS[name])

    def _set_signed(self, name: str, value: int) -> None:
        self.table.store(name, encode_sign_magnitude(value, SIGN_BITS[name]))

    def _sample_shaft(self) -> None:
        """Refresh the registers the firmware derives from the encoder.

        While torque is off, Goal_Position follows the present position, so that enabling
        torque holds the arm where it is instead of jumping to a stale goal.
        """
        raw = (self.mount_offset + degrees_to_ticks(self.shaft.angle_deg())) % TICKS_PER_TURN
        position = raw - self._signed("Homing_Offset")
        if not self.table.get("Phase") & PHASE_UNWRAPPED:
            position %= TICKS_PER_TURN
        self._set_signed("Present_Position", position)
        if not self.torque_enabled:
            self._set_signed("Goal_Position", position)
        off_goal = abs(self._signed("Goal_Position") - position) > MOVING_TOLERANCE
        self.table.store("Moving", int(self.torque_enabled and off_goal))

    def _react_to(self, touched: set[str]) -> None:
        if "Goal_Position" in touched:
            self._clamp_goal()
        if self.torque_enabled and touched & {"Goal_Position", "Torque_Enable"}:
            self.shaft.drive(self._goal_degrees())
        elif "Torque_Enable" in touched:
            self.shaft.drive(None)
        eeprom_writes = touched & set(EEPROM_REGISTERS)
        if eeprom_writes and self.table.get("Lock") == 0:
            self.flash.update(self.table.values(tuple(eeprom_writes)))
            self.flash_changed = True

    def _clamp_goal(self) -> None:
        """The firmware never aims outside Min/Max_Position_Limit: the calibration's safety range."""
        low, high = self.table.get("Min_Position_Limit"), self.table.get("Max_Position_Limit")
        self._set_signed("Goal_Position", min(max(self._signed("Goal_Position"), low), high))

    def _goal_degrees(self) -> float:
        """Goal_Position undone back to a shaft angle: add the homing offset, remove the mounting."""
        raw_goal = self._signed("Goal_Position") + self._signed("Homing_Offset")
        return ticks_to_degrees(wrap_half_turn(raw_goal - self.mount_offset))
