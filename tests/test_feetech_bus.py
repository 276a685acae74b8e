"""The simulated servo bus, driven with raw packets through SimBus.handle (no serial port)."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lerobot.motors.encoding_utils import encode_sign_magnitude

from course_lib.sim.feetech import REGISTERS, FrameParser, SimBus, SimServo, encode_packet
from course_lib.sim.feetech.control_table import TABLE_SIZE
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
    Frame,
)

FUZZ_EXAMPLES = 500
MOUNT_OFFSETS = [1234, 3000, 17, 2048, 4000, 600]


class FakeShaft:
    """A shaft that stays where a test puts it and remembers every drive() command."""

    def __init__(self, angle: float = 0.0) -> None:
        self.angle = angle
        self.drives: list[float | None] = []

    def angle_deg(self) -> float:
        return self.angle

    def drive(self, goal_deg: float | None) -> None:
        self.drives.append(goal_deg)


def make_bus(**bus_options) -> SimBus:
    servos = [SimServo(i + 1, FakeShaft(), offset) for i, offset in enumerate(MOUNT_OFFSETS)]
    return SimBus(servos, **bus_options)


def ask(bus: SimBus, motor_id: int, instruction: int, params: bytes = b"", **handle_options) -> list[Frame]:
    reply = bus.handle(encode_packet(motor_id, instruction, params), **handle_options)
    return FrameParser().feed(reply)


def address(name: str) -> int:
    return REGISTERS[name].address


def write(bus: SimBus, motor_id: int, name: str, value: int) -> list[Frame]:
    data = value.to_bytes(REGISTERS[name].size, "little")
    return ask(bus, motor_id, INST_WRITE, bytes([address(name)]) + data)


def read(bus: SimBus, motor_id: int, name: str) -> int:
    (status,) = ask(bus, motor_id, INST_READ, bytes([address(name), REGISTERS[name].size]))
    assert status.code == 0
    return int.from_bytes(status.params, "little")


def test_ping_gets_an_empty_status_from_that_servo_only():
    bus = make_bus()
    assert ask(bus, 3, INST_PING) == [Frame(3, 0, b"")]
    assert ask(bus, 42, INST_PING) == []


def test_identity_registers_are_what_lerobot_checks():
    bus = make_bus()
    assert read(bus, 1, "Model_Number") == 777
    versions = {
        (read(bus, i, "Firmware_Major_Version"), read(bus, i, "Firmware_Minor_Version")) for i in range(1, 7)
    }
    assert len(versions) == 1
    assert 110 <= read(bus, 1, "Present_Voltage") <= 130


def test_write_then_read_back_and_write_is_acknowledged():
    bus = make_bus()
    assert write(bus, 2, "P_Coefficient", 16) == [Frame(2, 0, b"")]
    assert read(bus, 2, "P_Coefficient") == 16
    assert read(bus, 1, "P_Coefficient") == 32


def test_refusals_get_the_instruction_error_bit():
    bus = make_bus()
    (read_only,) = write(bus, 1, "Present_Position", 100)
    (out_of_table,) = ask(bus, 1, INST_READ, bytes([TABLE_SIZE - 1, 2]))
    (unknown,) = ask(bus, 1, 0x42)
    (wrong_count,) = ask(bus, 1, INST_READ, bytes([56]))
    (bad_id,) = write(bus, 1, "ID", BROADCAST_ID)
    assert {f.code for f in (read_only, out_of_table, unknown, wrong_count, bad_id)} == {ERROR_INSTRUCTION}
    assert out_of_table.params == bytes(2)  # scservo slices the reply by the length it asked for
    assert bus.servos[0].motor_id == 1


def test_bad_checksum_gets_the_checksum_bit_and_changes_nothing():
    bus = make_bus()
    packet = bytearray(encode_packet(1, INST_WRITE, bytes([address("P_Coefficient"), 99])))
    packet[-1] ^= 0xFF
    assert FrameParser().feed(bus.handle(bytes(packet))) == [Frame(1, ERROR_CHECKSUM, b"")]
    assert read(bus, 1, "P_Coefficient") == 32


def test_sync_read_answers_in_the_order_asked():
    bus = make_bus()
    frames = ask(bus, BROADCAST_ID, INST_SYNC_READ, bytes([address("Model_Number"), 2, 5, 2, 4]))
    answers = [(f.motor_id, int.from_bytes(f.params, "little")) for f in frames]
    assert answers == [(5, 777), (2, 777), (4, 777)]


def test_sync_write_sets_each_servo_and_nobody_answers():
    bus = make_bus()
    params = bytes([address("P_Coefficient"), 1, 1, 10, 3, 30])
    assert ask(bus, BROADCAST_ID, INST_SYNC_WRITE, params) == []
    assert [read(bus, motor_id, "P_Coefficient") for motor_id in (1, 3, 2)] == [10, 30, 32]


def test_broadcast_ping_answers_in_id_order_and_broadcast_write_is_silent():
    servos = [SimServo(motor_id, FakeShaft(), 0) for motor_id in (4, 1, 3)]
    bus = SimBus(servos)
    assert [f.motor_id for f in ask(bus, BROADCAST_ID, INST_PING)] == [1, 3, 4]
    assert write(bus, BROADCAST_ID, "P_Coefficient", 5) == []
    assert [read(bus, i, "P_Coefficient") for i in (1, 3, 4)] == [5, 5, 5]


def test_reg_write_waits_for_action():
    bus = make_bus()
    ask(bus, 2, INST_REG_WRITE, bytes([address("P_Coefficient"), 7]))
    assert read(bus, 2, "P_Coefficient") == 32
    assert ask(bus, BROADCAST_ID, INST_ACTION) == []
    assert read(bus, 2, "P_Coefficient") == 7


def test_status_level_zero_answers_only_ping_and_read():
    bus = make_bus()
    write(bus, 1, "Response_Status_Level", 0)
    assert write(bus, 1, "P_Coefficient", 20) == []
    assert read(bus, 1, "P_Coefficient") == 20
    assert ask(bus, 1, INST_PING) == [Frame(1, 0, b"")]


def test_unplugged_servo_neither_hears_nor_answers():
    bus = make_bus()
    bus.servos[1].unplugged = True
    assert write(bus, 2, "P_Coefficient", 1) == []
    assert [f.motor_id for f in ask(bus, BROADCAST_ID, INST_PING)] == [1, 3, 4, 5, 6]
    bus.servos[1].unplugged = False
    assert read(bus, 2, "P_Coefficient") == 32


def test_servo_at_another_baud_rate_is_silent_until_the_line_matches():
    bus = make_bus()
    write(bus, 1, "Baud_Rate", 1)  # the 500 kbaud code
    assert ask(bus, 1, INST_PING, baudrate=1_000_000) == []
    assert ask(bus, 1, INST_PING, baudrate=500_000) == [Frame(1, 0, b"")]


def test_id_write_is_answered_under_the_old_id():
    bus = make_bus()
    assert write(bus, 1, "ID", 9) == [Frame(1, 0, b"")]
    assert ask(bus, 1, INST_PING) == []
    assert ask(bus, 9, INST_PING) == [Frame(9, 0, b"")]


def test_present_position_is_the_encoder_minus_the_homing_offset():
    bus = make_bus()
    servo = bus.servos[0]  # mounted at raw tick 1234
    servo.shaft.angle = 90.0  # +1024 ticks
    assert read(bus, 1, "Present_Position") == 2258
    write(bus, 1, "Homing_Offset", encode_sign_magnitude(-100, 11))
    assert read(bus, 1, "Present_Position") == 2358
    write(bus, 1, "Homing_Offset", 2258 - 2047)  # what LeRobot's set_half_turn_homings writes
    assert read(bus, 1, "Present_Position") == 2047


def test_goal_position_drives_the_shaft_only_with_torque_on_and_within_limits():
    bus = make_bus()
    shaft = bus.servos[0].shaft
    shaft.angle = 10.0
    assert read(bus, 1, "Goal_Position") == read(bus, 1, "Present_Position")  # torque off: follows
    write(bus, 1, "Torque_Enable", 1)
    assert shaft.drives[-1] == pytest.approx(10.0, abs=0.1)  # holds the pose, no jump
    write(bus, 1, "Goal_Position", 1234 + 512)  # mount offset + 45 degrees
    assert shaft.drives[-1] == pytest.approx(45.0)
    write(bus, 1, "Max_Position_Limit", 1234)
    write(bus, 1, "Goal_Position", 4000)
    assert (read(bus, 1, "Goal_Position"), shaft.drives[-1]) == (1234, pytest.approx(0.0))
    write(bus, 1, "Torque_Enable", 0)
    assert shaft.drives[-1] is None


def test_factory_reset_keeps_the_id():
    bus = make_bus()
    write(bus, 4, "P_Coefficient", 1)
    assert ask(bus, 4, INST_RESET) == [Frame(4, 0, b"")]
    assert (read(bus, 4, "P_Coefficient"), read(bus, 4, "ID")) == (32, 4)


def test_eeprom_reaches_flash_only_while_unlocked(tmp_path):
    persisted = []
    bus = make_bus(on_persist=lambda b: persisted.append(b.servos[0].flash["Homing_Offset"]))
    write(bus, 1, "Homing_Offset", 300)
    assert persisted == [300]
    write(bus, 1, "Lock", 1)
    write(bus, 1, "Min_Position_Limit", 500)
    assert read(bus, 1, "Min_Position_Limit") == 500  # in effect at once...
    assert persisted == [300] and bus.servos[0].flash["Min_Position_Limit"] == 0  # ...but not saved
    bus.save_state(tmp_path / "rig.json")
    bus.load_state(tmp_path / "rig.json")  # a power cycle
    after_restart = [read(bus, 1, name) for name in ("Homing_Offset", "Min_Position_Limit", "Lock")]
    assert after_restart == [300, 0, 0]


def test_saved_state_restarts_the_same_arm(tmp_path):
    bus = make_bus()
    write(bus, 2, "Homing_Offset", 950)
    write(bus, 2, "ID", 7)
    bus.save_state(tmp_path / "rig.json")
    saved = json.loads((tmp_path / "rig.json").read_text())
    assert saved["model"] == "sts3215"
    assert saved["motors"]["2"]["mount_offset"] == 3000
    assert saved["motors"]["2"]["eeprom"]["ID"] == 7

    restarted = SimBus([SimServo(i + 1, FakeShaft(), 0) for i in range(6)])
    restarted.load_state(tmp_path / "rig.json")
    assert ask(restarted, 2, INST_PING) == []
    assert read(restarted, 7, "Present_Position") == read(bus, 7, "Present_Position") == 3000 - 950


def assert_well_formed_replies(reply: bytes) -> None:
    """Nothing but whole status packets, each with a correct checksum and a known error byte."""
    frames = FrameParser().feed(reply)
    assert b"".join(encode_packet(f.motor_id, f.code, f.params) for f in frames) == reply
    assert all(f.checksum_ok and f.code in (0, ERROR_CHECKSUM, ERROR_INSTRUCTION) for f in frames)
    assert all(f.motor_id < BROADCAST_ID for f in frames)


def assert_servos_still_work(bus: SimBus) -> None:
    for servo in bus.servos:
        assert len(servo.read(0, TABLE_SIZE)) == TABLE_SIZE


INSTRUCTIONS = [
    INST_PING, INST_READ, INST_WRITE, INST_REG_WRITE, INST_ACTION, INST_RESET, INST_SYNC_READ, INST_SYNC_WRITE
]
register_addresses = st.sampled_from(sorted({r.address for r in REGISTERS.values()}))
plausible_params = st.one_of(
    st.binary(max_size=10),
    st.builds(
        lambda a, n, rest: bytes([a, n]) + rest, register_addresses, st.integers(0, 4), st.binary(max_size=8)
    ),
)
valid_packets = st.builds(
    encode_packet,
    motor_id=st.sampled_from([1, 2, 6, 9, BROADCAST_ID]),
    code=st.one_of(st.sampled_from(INSTRUCTIONS), st.integers(0, 255)),
    params=plausible_params,
)


@st.composite
def perturbed_packets(draw) -> bytes:
    packet = bytearray(draw(valid_packets))
    where = draw(st.integers(0, len(packet) - 1))
    damage = draw(st.sampled_from(["none", "flip", "cut", "insert", "length"]))
    if damage == "flip":
        packet[where] ^= draw(st.integers(1, 255))
    elif damage == "cut":
        del packet[where:]
    elif damage == "insert":
        packet.insert(where, draw(st.integers(0, 255)))
    elif damage == "length":
        packet[3] = draw(st.integers(0, 255))
    return bytes(packet)


fuzz_count = {"random_bytes": 0, "perturbed_packets": 0}


@pytest.fixture(autouse=True, scope="module")
def print_fuzz_counts():
    """Say how many examples the fuzz tests ran (shown with pytest -s)."""
    yield
    print(f"\nbus fuzz examples run: {fuzz_count}")


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None)
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_fuzz_random_bytes_never_break_the_bus(chunks):
    fuzz_count["random_bytes"] += 1
    bus = make_bus()
    for chunk in chunks:
        assert_well_formed_replies(bus.handle(b"\xff\xff" + chunk))
    assert_servos_still_work(bus)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None)
@given(st.lists(perturbed_packets(), min_size=1, max_size=6))
def test_fuzz_perturbed_packets_get_well_formed_answers(packets):
    fuzz_count["perturbed_packets"] += 1
    bus = make_bus()
    for packet in packets:
        assert_well_formed_replies(bus.handle(packet))
    assert_servos_still_work(bus)
