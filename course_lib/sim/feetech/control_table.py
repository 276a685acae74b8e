"""The STS3215's control table: its register memory, what a host may write, its factory values.

A Feetech servo is configured and commanded entirely through a small block of memory: the host
writes bytes at an address (Goal_Position lives at 42) and reads others back (Present_Position
at 56). The addresses and sizes come from LeRobot's own table, so the simulated servo and
LeRobot cannot disagree about the memory map; this module adds the access rules and loads the
factory values from ``data/sts3215_factory.json``.

Addresses below 40 are EEPROM: the servo keeps them in flash across power cycles (ID, baud rate,
calibration). From 40 on it is RAM, back to factory values at every power-on.
"""

import json
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache

from lerobot.motors.feetech.tables import (
    STS_SMS_SERIES_BAUDRATE_TABLE,
    STS_SMS_SERIES_CONTROL_TABLE,
    STS_SMS_SERIES_ENCODINGS_TABLE,
)

from course_lib.config import DATA_DIR
from course_lib.sim.feetech.protocol import BROADCAST_ID, InstructionError

FACTORY_FILE = DATA_DIR / "sts3215_factory.json"

EEPROM_END = 40

# Registers the firmware fills in itself; a host's write to them is refused.
READ_ONLY = frozenset(
    {
        "Firmware_Major_Version",
        "Firmware_Minor_Version",
        "Model_Number",
        "Present_Position",
        "Present_Velocity",
        "Present_Load",
        "Present_Voltage",
        "Present_Temperature",
        "Status",
        "Moving",
        "Present_Current",
        "Goal_Position_2",
    }
)

# Baud_Rate holds a code, not a speed: 0 = 1 Mbaud, 1 = 500 kbaud, ...
BAUDRATE_BY_CODE = {code: baudrate for baudrate, code in STS_SMS_SERIES_BAUDRATE_TABLE.items()}

# The firmware refuses values it could not use: an ID the broadcast address would shadow, a
# baud-rate code it has no speed for, a position limit beyond one turn of the encoder.
HIGHEST_VALUE = {
    "ID": BROADCAST_ID - 1,
    "Baud_Rate": max(BAUDRATE_BY_CODE),
    "Min_Position_Limit": 4095,
    "Max_Position_Limit": 4095,
}


@dataclass(frozen=True)
class Register:
    name: str
    address: int
    size: int
    writable: bool

    @property
    def in_eeprom(self) -> bool:
        return self.address < EEPROM_END

    @property
    def span(self) -> range:
        return range(self.address, self.address + self.size)


def _build_registers() -> dict[str, Register]:
    registers = {}
    for lerobot_name, (address, size) in STS_SMS_SERIES_CONTROL_TABLE.items():
        name = lerobot_name.strip()  # LeRobot spells "Acceleration_Multiplier " with a space
        registers[name] = Register(name, address, size, writable=name not in READ_ONLY)
    return registers


REGISTERS: dict[str, Register] = _build_registers()
TABLE_SIZE = max(register.span.stop for register in REGISTERS.values())
EEPROM_REGISTERS: tuple[str, ...] = tuple(r.name for r in REGISTERS.values() if r.writable and r.in_eeprom)
# Bytes a host may write. Gaps between registers are not among them.
WRITABLE_BYTES = frozenset(a for r in REGISTERS.values() if r.writable for a in r.span)
# Which registers use sign-magnitude (and at which bit the sign sits), e.g. Homing_Offset: 11.
SIGN_BITS = {name: bit for name, bit in STS_SMS_SERIES_ENCODINGS_TABLE.items() if name in REGISTERS}


@cache
def _factory_file_values() -> dict[str, int]:
    registers = json.loads(FACTORY_FILE.read_text())["registers"]
    unknown = set(registers) - set(REGISTERS)
    if unknown:
        raise KeyError(f"{FACTORY_FILE} names registers the STS3215 does not have: {sorted(unknown)}")
    return registers


def factory_values() -> dict[str, int]:
    """A new STS3215's register values, by name (a fresh copy: change it freely)."""
    return dict(_factory_file_values())


class ControlTable:
    """One servo's register memory, byte for byte as the firmware holds it."""

    def __init__(self, values: dict[str, int]) -> None:
        self._memory = bytearray(TABLE_SIZE)
        for name, value in values.items():
            self.store(name, value)
        _check_highest_values(self._memory, HIGHEST_VALUE.keys())

    def get(self, name: str) -> int:
        return _value_in(self._memory, REGISTERS[name])

    def store(self, name: str, value: int) -> None:
        """Store a value as the firmware does (no access check: the servo itself may write anything)."""
        register = REGISTERS[name]
        self._memory[register.span.start : register.span.stop] = value.to_bytes(register.size, "little")

    def values(self, names: tuple[str, ...]) -> dict[str, int]:
        return {name: self.get(name) for name in names}

    def read(self, address: int, length: int) -> bytes:
        """A host's READ: any span inside the table, gaps included (they read as zero)."""
        if length < 1 or address + length > TABLE_SIZE:
            raise InstructionError(f"cannot read {length} bytes at address {address}")
        return bytes(self._memory[address : address + length])

    def check_write(self, address: int, data: bytes) -> None:
        """Raise ``InstructionError`` unless a host may write ``data`` at ``address``."""
        self._after_write(address, data)

    def write(self, address: int, data: bytes) -> set[str]:
        """A host's WRITE; returns the names of the registers it touched."""
        self._memory = self._after_write(address, data)
        return _registers_touched(address, len(data))

    def _after_write(self, address: int, data: bytes) -> bytearray:
        """The memory as it would be after the write, or ``InstructionError``."""
        span = range(address, address + len(data))
        if not data or not all(a in WRITABLE_BYTES for a in span):
            raise InstructionError(f"cannot write {len(data)} bytes at address {address}")
        memory = bytearray(self._memory)
        memory[span.start : span.stop] = data
        _check_highest_values(memory, _registers_touched(address, len(data)) & HIGHEST_VALUE.keys())
        return memory


def _value_in(memory: bytearray, register: Register) -> int:
    return int.from_bytes(memory[register.span.start : register.span.stop], "little")


def _check_highest_values(memory: bytearray, names: Iterable[str]) -> None:
    for name in names:
        value = _value_in(memory, REGISTERS[name])
        if value > HIGHEST_VALUE[name]:
            raise InstructionError(f"{name} cannot be {value} (at most {HIGHEST_VALUE[name]})")


def _registers_touched(address: int, length: int) -> set[str]:
    span = range(address, address + length)
    return {r.name for r in REGISTERS.values() if r.span.start < span.stop and span.start < r.span.stop}
