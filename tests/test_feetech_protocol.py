"""Feetech protocol 0 framing: checksums, the status packet layout, the incremental parser."""

import pytest
import scservo_sdk as scs
from hypothesis import given, settings
from hypothesis import strategies as st

from course_lib.sim.feetech.protocol import Frame, FrameParser, checksum, encode_packet

FUZZ_EXAMPLES = 400


class RecordingPort:
    """Just enough of scservo's PortHandler for its packet handler to send through."""

    is_using = False

    def __init__(self) -> None:
        self.sent = b""

    def clearPort(self) -> None:  # noqa: N802 (scservo's name)
        pass

    def writePort(self, packet: list[int]) -> int:  # noqa: N802
        self.sent += bytes(packet)
        return len(packet)


def test_checksum_of_a_ping_to_servo_1():
    # ~(id 1 + length 2 + PING 1) & 0xFF
    assert checksum(bytes([1, 2, 1])) == 0xFB
    assert encode_packet(1, scs.INST_PING) == bytes([0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB])


def test_packets_are_byte_for_byte_what_scservo_sends():
    port = RecordingPort()
    scs.PacketHandler(0).writeTxOnly(port, 3, 42, 2, [0x00, 0x08])
    assert encode_packet(3, scs.INST_WRITE, bytes([42, 0x00, 0x08])) == port.sent


def test_status_packet_layout():
    status = encode_packet(3, 0x40, b"\x01\x02")
    assert status[:2] == b"\xff\xff"
    assert status[2:5] == bytes([3, 4, 0x40])  # id, length = 2 params + 2, error byte
    assert status[5:7] == b"\x01\x02"
    assert status[7] == checksum(status[2:7])


def test_a_packet_fed_one_byte_at_a_time_comes_out_once_complete():
    packet = encode_packet(5, scs.INST_READ, bytes([56, 2]))
    parser = FrameParser()
    assert all(parser.feed(packet[i : i + 1]) == [] for i in range(len(packet) - 1))
    assert parser.feed(packet[-1:]) == [Frame(5, scs.INST_READ, bytes([56, 2]))]


def test_two_and_a_half_packets_in_one_chunk():
    first, second = encode_packet(1, scs.INST_PING), encode_packet(2, scs.INST_PING)
    parser = FrameParser()
    frames = parser.feed(first + second + second[:3])
    assert [f.motor_id for f in frames] == [1, 2]
    assert [f.motor_id for f in parser.feed(second[3:])] == [2]


def test_resynchronises_after_garbage_stray_ff_and_impossible_lengths():
    packet = encode_packet(4, scs.INST_PING)
    garbage = b"\x00\x13\xff\x42" + b"\xff\xff\xff" + b"\xff\xff\x01\x00" + b"\xff\xff\x01\xfb"
    assert FrameParser().feed(garbage + packet) == [Frame(4, scs.INST_PING, b"")]


def test_bad_checksum_is_returned_flagged():
    packet = bytearray(encode_packet(2, scs.INST_WRITE, bytes([40, 1])))
    packet[-1] ^= 0x55
    (frame,) = FrameParser().feed(bytes(packet))
    assert (frame.motor_id, frame.checksum_ok) == (2, False)


def test_reset_forgets_a_half_received_packet():
    parser = FrameParser()
    parser.feed(b"\xff\xff\x01\x20\x03")  # promises 32 more bytes that never come
    parser.reset()
    assert parser.feed(encode_packet(1, scs.INST_PING)) == [Frame(1, scs.INST_PING, b"")]


packets = st.builds(
    encode_packet,
    motor_id=st.integers(0, 0xFE),
    code=st.integers(0, 255),
    params=st.binary(max_size=20),
)
# Line noise that cannot contain a header: everything but 0xFF.
noise = st.binary(max_size=12).map(lambda b: b.replace(b"\xff", b"\x00"))
# Random bytes rarely contain a header, so streams mix them with packets and stray FFs.
streams = st.lists(
    st.one_of(st.binary(max_size=8), packets, st.sampled_from([b"\xff", b"\xff\xff"])), max_size=12
).map(b"".join)

fuzz_count = {"chunks": 0, "embedded": 0}


@pytest.fixture(autouse=True, scope="module")
def print_fuzz_counts():
    """Say how many examples the fuzz tests ran (shown with pytest -s)."""
    yield
    print(f"\nprotocol fuzz examples run: {fuzz_count}")


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None)
@given(stream=streams, cuts=st.lists(st.integers(0, 300), max_size=10))
def test_fuzz_chunking_never_changes_what_is_parsed(stream, cuts):
    fuzz_count["chunks"] += 1
    whole = FrameParser().feed(stream)
    parser, chunked = FrameParser(), []
    bounds = [0, *sorted(cuts), len(stream)]
    for start, end in zip(bounds, bounds[1:]):
        chunked += parser.feed(stream[start:end])
    assert chunked == whole




@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None)
@given(st.lists(st.tuples(noise, packets), max_size=6))
def test_fuzz_every_packet_is_found_between_noise(noisy_packets):
    fuzz_count["embedded"] += 1
    stream = b"".join(junk + packet for junk, packet in noisy_packets)
    frames = FrameParser().feed(stream)
    assert [encode_packet(f.motor_id, f.code, f.params) for f in frames] == [p for _, p in noisy_packets]
    assert all(f.checksum_ok for f in frames)

