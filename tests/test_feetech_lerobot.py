"""LeRobot's own FeetechMotorsBus, SOFollower and SOLeader talking to the simulated bus over a pty."""

import json
import os
import random
import select
import termios
import time
from pathlib import Path

import pytest
from lerobot.motors import Motor, MotorCalibration, MotorNormMode
from lerobot.motors.encoding_utils import encode_sign_magnitude
from lerobot.motors.feetech import FeetechMotorsBus
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig
from lerobot.teleoperators.so_leader import SOLeader, SOLeaderTeleopConfig

from course_lib.sim.feetech import (
    REGISTERS,
    FrameParser,
    PtyPort,
    SimBus,
    SimServo,
    encode_packet,
    wait_longer_for_replies,
)
from course_lib.sim.feetech.protocol import INST_READ, Frame
from course_lib.sim.feetech.pty_port import announce_reply_window, line_speed

NAMES = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
BODY = NAMES[:-1]
POSE_DEG = [12.5, -33.0, 40.0, -7.25, 25.0, 3.0]
# Ranges centred on 2047, so that LeRobot's degrees (measured from the range's middle) are the
# shaft angles themselves; the gripper's range is a 0-100 scale instead.
RANGE = (1047, 3047)
GRIPPER_RANGE = (2000, 3000)
FAIL_FAST_S = 5


class FakeShaft:
    """A shaft that stays where a test puts it and remembers every drive() command."""

    def __init__(self) -> None:
        self.angle = 0.0
        self.drives: list[float | None] = []

    def angle_deg(self) -> float:
        return self.angle

    def drive(self, goal_deg: float | None) -> None:
        self.drives.append(goal_deg)


def random_mount_offsets(seed: int) -> list[int]:
    # Never 4095: set_half_turn_homings would then need a homing offset of 2048, one more than
    # Homing_Offset's 11-bit magnitude holds, and LeRobot raises ValueError.
    rng = random.Random(seed)
    return [rng.randrange(4095) for _ in NAMES]


def start_rig(
    registers: list[dict[str, int]] | None = None, seed: int = 0, link: Path | None = None
) -> tuple[PtyPort, list[FakeShaft]]:
    shafts = [FakeShaft() for _ in NAMES]
    registers = registers or [{} for _ in NAMES]
    offsets = random_mount_offsets(seed)
    servos = [SimServo(i + 1, shafts[i], offsets[i], registers[i]) for i in range(len(NAMES))]
    return PtyPort(SimBus(servos), link).start(), shafts


@pytest.fixture
def rig():
    port, shafts = start_rig()
    yield port, shafts
    port.stop()


def arm_motors() -> dict[str, Motor]:
    return {name: Motor(i + 1, "sts3215", MotorNormMode.DEGREES) for i, name in enumerate(NAMES)}


def lerobot_bus(port: str) -> FeetechMotorsBus:
    """LeRobot's bus for the six arm motors, waiting longer for replies: the servos are a thread here."""
    return wait_longer_for_replies(FeetechMotorsBus(port, arm_motors()))


def wait_until_the_bus_has_caught_up(bus: FeetechMotorsBus) -> None:
    """A sync write is fire-and-forget: LeRobot returns before the servos have the packet.

    The bus handles packets in order, so once a later read is answered the write is done.
    """
    bus.read("ID", NAMES[0])


def speed_set_on(tty_path: str) -> int | None:
    fd = os.open(tty_path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        return line_speed(fd)
    finally:
        os.close(fd)


def test_connect_reads_the_raw_encoder_and_disconnects(rig):
    port, shafts = rig
    shafts[0].angle = 90.0
    bus = lerobot_bus(port.path)
    bus.connect()  # the handshake: ping and model number of every ID, same firmware everywhere
    assert speed_set_on(port.path) == 1_000_000
    raw = bus.sync_read("Present_Position", normalize=False)
    offsets = random_mount_offsets(0)
    assert raw["shoulder_pan"] == (offsets[0] + 1024) % 4096
    assert raw["gripper"] == offsets[5]
    bus.disconnect()
    assert not bus.is_connected
    assert all(shaft.drives[-1] is None for shaft in shafts)  # disconnect disables torque


def test_calibration_written_is_read_back_and_half_turn_homing_centres(rig):
    port, _ = rig
    bus = lerobot_bus(port.path)
    bus.connect()
    calibration = {
        name: MotorCalibration(i + 1, 0, homing_offset=100 * i - 300, range_min=500, range_max=3500)
        for i, name in enumerate(NAMES)
    }
    bus.write_calibration(calibration)
    assert bus.read_calibration() == calibration
    assert bus.is_calibrated
    bus.set_half_turn_homings()
    assert set(bus.sync_read("Present_Position", normalize=False).values()) == {2047}
    bus.disconnect()


def test_degrees_after_calibration_are_shaft_angles_both_ways(rig):
    port, shafts = rig
    bus = lerobot_bus(port.path)
    bus.connect()
    homings = bus.set_half_turn_homings()  # every shaft at 0 degrees: the middle of its travel
    bus.write_calibration(
        {name: MotorCalibration(i + 1, 0, homings[name], 0, 4095) for i, name in enumerate(NAMES)}
    )
    for shaft, angle in zip(shafts, POSE_DEG):
        shaft.angle = angle
    degrees = bus.sync_read("Present_Position")
    assert [degrees[name] for name in NAMES] == pytest.approx(POSE_DEG, abs=0.1)

    bus.enable_torque()
    goals = [-20.0, 15.0, 0.0, 33.3, -40.0, 8.0]
    bus.sync_write("Goal_Position", dict(zip(NAMES, goals)))
    wait_until_the_bus_has_caught_up(bus)
    assert [shaft.drives[-1] for shaft in shafts] == pytest.approx(goals, abs=0.1)
    bus.disable_torque()
    assert all(shaft.drives[-1] is None for shaft in shafts)
    bus.disconnect()


def calibrated_registers(seed: int) -> tuple[list[dict[str, int]], dict]:
    """EEPROM contents of an arm calibrated with every shaft at 0 degrees, and LeRobot's file for it."""
    registers, calibration_file = [], {}
    for i, (name, offset) in enumerate(zip(NAMES, random_mount_offsets(seed))):
        homing = offset - 2047
        low, high = GRIPPER_RANGE if name == "gripper" else RANGE
        registers.append(
            {
                "Homing_Offset": encode_sign_magnitude(homing, 11),
                "Min_Position_Limit": low,
                "Max_Position_Limit": high,
            }
        )
        calibration_file[name] = {
            "id": i + 1,
            "drive_mode": 0,
            "homing_offset": homing,
            "range_min": low,
            "range_max": high,
        }
    return registers, calibration_file


@pytest.fixture
def calibrated_rig(tmp_path):
    registers, calibration_file = calibrated_registers(seed=1)
    (tmp_path / "t.json").write_text(json.dumps(calibration_file))
    port, shafts = start_rig(registers, seed=1)
    for shaft, angle in zip(shafts, POSE_DEG):
        shaft.angle = angle
    yield port, shafts, tmp_path
    port.stop()


def expected_gripper_percent(angle: float) -> float:
    low, high = GRIPPER_RANGE
    return (2047 + round(angle * 4096 / 360) - low) / (high - low) * 100


def test_so_follower_connects_observes_acts_and_disconnects(calibrated_rig):
    port, shafts, calibration_dir = calibrated_rig
    config = SOFollowerRobotConfig(port=port.path, id="t", calibration_dir=calibration_dir, cameras={})
    robot = SOFollower(config)
    wait_longer_for_replies(robot.bus)
    robot.connect()  # no calibration prompt: the motors already hold the file's calibration
    assert robot.is_calibrated
    servos = port.bus.servos
    assert [s.table.get("P_Coefficient") for s in servos] == [16] * 6  # configure() ran
    assert servos[5].table.get("Max_Torque_Limit") == 500

    observation = robot.get_observation()
    assert [observation[f"{name}.pos"] for name in BODY] == pytest.approx(POSE_DEG[:5], abs=0.5)
    assert observation["gripper.pos"] == pytest.approx(expected_gripper_percent(POSE_DEG[5]), abs=0.5)

    robot.send_action({"shoulder_pan.pos": -15.0, "elbow_flex.pos": 30.0})
    wait_until_the_bus_has_caught_up(robot.bus)
    assert shafts[0].drives[-1] == pytest.approx(-15.0, abs=0.1)
    assert shafts[2].drives[-1] == pytest.approx(30.0, abs=0.1)
    robot.disconnect()
    assert all(shaft.drives[-1] is None for shaft in shafts)


def test_so_leader_connects_and_reads_the_pose(calibrated_rig):
    port, _, calibration_dir = calibrated_rig
    leader = SOLeader(SOLeaderTeleopConfig(port=port.path, id="t", calibration_dir=calibration_dir))
    wait_longer_for_replies(leader.bus)
    leader.connect()
    assert leader.is_calibrated
    action = leader.get_action()
    assert [action[f"{name}.pos"] for name in BODY] == pytest.approx(POSE_DEG[:5], abs=0.5)
    leader.disconnect()


def test_setup_motor_finds_a_new_servo_and_gives_it_its_id_and_baud_rate():
    new_servo = SimServo(1, FakeShaft(), 5, registers={"Baud_Rate": 1})  # 500 kbaud, ID 1
    with PtyPort(SimBus([new_servo])) as port:
        bus = wait_longer_for_replies(
            FeetechMotorsBus(port.path, {"gripper": Motor(6, "sts3215", MotorNormMode.RANGE_0_100)}))
        bus.setup_motor("gripper")  # scans baud rates with broadcast pings, writes ID then baud
        assert (new_servo.motor_id, new_servo.baudrate) == (6, 1_000_000)
        assert (new_servo.flash["ID"], new_servo.flash["Baud_Rate"]) == (6, 0)  # unlocked: saved
        assert bus.ping("gripper") == 777
        bus.port_handler.closePort()


def test_the_port_can_be_reached_through_a_stable_link(tmp_path):
    link = tmp_path / "so100_follower"
    port, _ = start_rig(link=link)
    assert os.path.realpath(link) == port.path
    bus = lerobot_bus(str(link))
    bus.connect()
    bus.disconnect()
    port.stop()
    assert not link.exists() and not link.is_symlink()


def fails_fast(error: type[Exception], match: str, bus: FeetechMotorsBus) -> None:
    start = time.monotonic()
    with pytest.raises(error, match=match):
        bus.connect()
    assert time.monotonic() - start < FAIL_FAST_S


def test_a_port_that_does_not_exist():
    fails_fast(ConnectionError, "Could not connect on port", lerobot_bus("/dev/no-such-serial-port"))


def test_an_unplugged_motor_is_reported_missing(rig):
    port, _ = rig
    port.bus.servos[2].unplugged = True
    fails_fast(RuntimeError, r"Missing motor IDs:\n  - 3 ", lerobot_bus(port.path))


def test_a_pty_nobody_serves_times_out_as_missing_motors():
    master, slave = os.openpty()
    try:
        # LeRobot's own wait: nothing answers, however long it waits (lerobot_bus() would wait longer)
        fails_fast(RuntimeError, "Missing motor IDs", FeetechMotorsBus(os.ttyname(slave), arm_motors()))
    finally:
        os.close(master)
        os.close(slave)


# ----- late replies -------------------------------------------------------------------------------
# LeRobot stops waiting for a reply after about 50 ms, and its driver takes the next well-formed reply
# from the right motor as the answer to its next request: a reply sent after that would be read as
# another register's value. These tests make the simulated servos late on purpose.
CALIBRATED = {"Min_Position_Limit": 795, "Max_Position_Limit": 3299}  # a follower's elbow, as calibrated


class LateBus(SimBus):
    """Servos that answer the next packet only after ``late_by_s`` (a rig starved of CPU), or twice."""

    def __init__(self, servos: list[SimServo]) -> None:
        super().__init__(servos)
        self.late_by_s = 0.0
        self.answer_twice = False

    def replies(self, data: bytes, baudrate: int | None = None) -> list[bytes]:
        time.sleep(self.late_by_s)
        self.late_by_s = 0.0
        replies = super().replies(data, baudrate)
        if self.answer_twice and replies:
            self.answer_twice = False
            replies[-1] *= 2  # the same status packet again: one left over in the host's input
        return replies


@pytest.fixture
def late_port():
    offsets = random_mount_offsets(0)
    servos = [SimServo(i + 1, FakeShaft(), offset, dict(CALIBRATED)) for i, offset in enumerate(offsets)]
    with PtyPort(LateBus(servos)) as port:
        yield port


def raw_read_packet(name: str, motor_id: int = 1) -> bytes:
    return encode_packet(motor_id, INST_READ, bytes([REGISTERS[name].address, REGISTERS[name].size]))


def frames_received(fd: int, wait_s: float) -> list[Frame]:
    """Every status packet that reaches ``fd`` within ``wait_s``."""
    received, deadline = b"", time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        if select.select([fd], [], [], left)[0]:
            received += os.read(fd, 4096)
    return FrameParser().feed(received)


@pytest.fixture
def host_fd(late_port):
    """The host's end of the port, opened as pyserial opens it (the port has made it raw), at the servos' speed."""
    fd = os.open(late_port.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    attributes = termios.tcgetattr(fd)
    attributes[4] = attributes[5] = termios.B1000000
    termios.tcsetattr(fd, termios.TCSANOW, attributes)
    yield fd
    os.close(fd)


def value_of(frame: Frame) -> int:
    return int.from_bytes(frame.params, "little")


def test_a_reply_later_than_lerobots_wait_is_never_sent(late_port, host_fd):
    late_port.bus.late_by_s = 0.3  # LeRobot (no window announced) waits 50 ms
    os.write(host_fd, raw_read_packet("Min_Position_Limit"))
    assert frames_received(host_fd, wait_s=1.0) == []
    os.write(host_fd, raw_read_packet("Max_Position_Limit"))  # on time: answered
    assert [value_of(frame) for frame in frames_received(host_fd, wait_s=1.0)] == [3299]


def test_a_host_that_announces_a_longer_wait_gets_its_late_reply(late_port, host_fd):
    announce_reply_window(host_fd, 2.0)
    late_port.bus.late_by_s = 0.3
    os.write(host_fd, raw_read_packet("Min_Position_Limit"))
    assert [value_of(frame) for frame in frames_received(host_fd, wait_s=1.5)] == [795]


def test_of_two_packets_that_came_together_only_the_last_is_answered(late_port, host_fd):
    """A host that sent a second packet has stopped waiting for the first one's reply."""
    announce_reply_window(host_fd, 2.0)  # so that a slow machine cannot make this reply late
    os.write(host_fd, raw_read_packet("Min_Position_Limit") + raw_read_packet("Max_Position_Limit"))
    assert [value_of(frame) for frame in frames_received(host_fd, wait_s=1.0)] == [3299]


def test_lerobot_never_reads_a_late_reply_as_the_answer_to_its_next_request(late_port):
    """The symptom: ``range_max`` read as the calibration's ``range_min``, the previous request's answer."""
    bus = FeetechMotorsBus(late_port.path, arm_motors())  # LeRobot's own 50 ms wait
    bus.connect(handshake=False)
    late_port.bus.late_by_s = 0.5
    with pytest.raises(ConnectionError, match="no status packet"):
        bus.read("Min_Position_Limit", NAMES[0], normalize=False)
    time.sleep(1.0)  # long after the late reply would have come
    # Retries only for a reply dropped because this busy machine made it late, never a wrong one.
    assert bus.read("Max_Position_Limit", NAMES[0], normalize=False, num_retry=5) == 3299
    bus.disconnect(disable_torque=False)


def test_a_reply_left_in_the_input_is_dropped_before_the_next_request(late_port):
    bus = lerobot_bus(late_port.path)
    bus.connect(handshake=False)
    late_port.bus.answer_twice = True
    assert bus.read("Min_Position_Limit", NAMES[0], normalize=False) == 795
    assert bus.read("Max_Position_Limit", NAMES[0], normalize=False) == 3299  # not the copy of 795 left behind
    bus.disconnect(disable_torque=False)
