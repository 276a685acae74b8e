"""The policy server's transport: exact bytes, no pickle, clear refusals, a server no bad client can kill."""

from __future__ import annotations

import json
import os
import socket
import stat
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from course_lib.deploy import server as server_module
from course_lib.deploy.client import PolicyClient, ServerError, ServerUnavailable
from course_lib.deploy.policies import DummyPolicy, LeRobotChunkPolicy, features_of, load_chunk_policy
from course_lib.deploy.protocol import (
    MAX_HEADER_BYTES, MAX_MESSAGE_BYTES, ConnectionClosed, Message, ProtocolError, encode, recv_message, send_message,
)
from course_lib.deploy.server import PolicyServer

INSTRUCTION = "pick the red cube and place it in the bin"
TOKEN = "a-shared-token-of-31-characters"  # a server refuses a token shorter than 16 characters


# ── Helpers ─────────────────────────────────────────────────────────────────────────────────


@pytest.fixture
def server(socket_path: Path):
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start() as served:
        yield served


@pytest.fixture
def client(server: PolicyServer):
    with PolicyClient(socket_path=server.socket_path, timeout_s=5.0) as connected:
        yield connected


@contextmanager
def serving(policy: DummyPolicy | LeRobotChunkPolicy, socket_path: Path,
            timeout_s: float = 5.0) -> Iterator[PolicyClient]:
    """A server for ``policy`` on a background thread, and a client for it."""
    with PolicyServer(policy, socket_path=socket_path).start():
        with PolicyClient(socket_path=socket_path, timeout_s=timeout_s) as client:
            yield client


def observation(image_shape: tuple[int, ...] = (96, 128, 3)) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"state": rng.uniform(-90, 90, 6).astype(np.float32),
            "front": rng.integers(0, 256, image_shape, dtype=np.uint8)}


def frame(header: dict) -> bytes:
    """A hand-made message with this header and no payload, as a misbehaving client would send it."""
    data = json.dumps(header).encode()
    return struct.pack(">I", len(data)) + data


def raw_connection(path: Path) -> socket.socket:
    connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    connection.settimeout(5.0)  # a server that waited for bytes it should have refused fails the test, not hangs it
    connection.connect(str(path))
    return connection


def refused_then_hung_up(path: Path, data: bytes) -> str:
    """Send ``data`` raw; the server must answer with an error and then close the connection."""
    with raw_connection(path) as connection:
        connection.sendall(data)
        reply = recv_message(connection)
        with pytest.raises(ConnectionClosed):
            recv_message(connection)
    assert reply.kind == "error"
    return reply.fields["message"]


def assert_serves_new_clients(server: PolicyServer) -> None:
    with PolicyClient(socket_path=server.socket_path, timeout_s=5.0) as fresh:
        assert fresh.health()["status"] == "ok"


def exchange(*message: object) -> Message:
    """``message`` sent through a connected socket pair and read back."""
    sender, receiver = socket.socketpair()
    with sender, receiver:
        send_message(sender, *message)
        return recv_message(receiver)


class FailingPolicy(DummyPolicy):
    def predict_chunk(self, observation, instruction):
        raise RuntimeError("the model's weights are on another disk")


class NaNPolicy(DummyPolicy):
    def predict_chunk(self, observation, instruction):
        chunk = super().predict_chunk(observation, instruction)
        chunk[3, 1] = np.nan
        return chunk


# ── The wire format ─────────────────────────────────────────────────────────────────────────


def test_arrays_of_every_allowed_dtype_round_trip_bit_exactly():
    rng = np.random.default_rng(1)
    floats = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, 3.4e38])
    arrays = {
        "uint8": rng.integers(0, 256, (4, 5, 3), dtype=np.uint8),
        "float32": floats.astype(np.float32),
        "float64": np.append(floats, np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", np.float64)),  # a NaN payload
        "int64": np.array([np.iinfo(np.int64).min, -1, 0, np.iinfo(np.int64).max]),
        "bool": np.array([[True, False], [False, True]]),
        "scalar": np.array(7.5),
        "empty": np.zeros((0, 6), np.float32),
        "transposed": rng.standard_normal((3, 4)).T,  # not C-contiguous on this side
        "big_endian": np.arange(5, dtype=">f4"),
    }
    received = exchange("infer", {"instruction": INSTRUCTION, "n": 3}, arrays)
    assert received.kind == "infer" and received.fields == {"instruction": INSTRUCTION, "n": 3}
    assert list(received.arrays) == list(arrays)
    for name, sent in arrays.items():
        got = received.arrays[name]
        assert got.shape == sent.shape and got.dtype == sent.dtype.newbyteorder("<"), name
        assert got.tobytes() == np.ascontiguousarray(sent, dtype=got.dtype).tobytes(), name


@pytest.mark.parametrize("array", [np.zeros(3, np.float16), np.array([object()]), np.zeros(2, np.complex64)])
def test_dtypes_outside_the_whitelist_are_refused_by_name(array):
    with pytest.raises(ProtocolError, match=f"dtype {array.dtype.name}.*uint8, float32, float64, int64, bool"):
        encode("infer", {}, {"x": array})


@pytest.mark.parametrize("spec, problem", [
    ({"name": "x", "dtype": "float32", "shape": [2, 3], "nbytes": 10}, "announces 10 bytes.*takes 24"),
    ({"name": "x", "dtype": "object", "shape": [1], "nbytes": 8}, "unknown dtype 'object'"),
    ({"name": "x", "dtype": "uint8", "shape": [-1], "nbytes": 0}, "non-negative integers"),
])
def test_array_descriptions_that_do_not_add_up_are_refused(spec, problem):
    sender, receiver = socket.socketpair()
    with sender, receiver:
        sender.sendall(frame({"v": 1, "type": "infer", "arrays": [spec]}))
        with pytest.raises(ProtocolError, match=problem):
            recv_message(receiver)


def test_an_oversized_body_is_refused_before_it_is_read():
    sender, receiver = socket.socketpair()
    with sender, receiver:
        receiver.settimeout(2.0)  # reading the announced gigabyte would time out instead of failing at once
        huge = {"name": "front", "dtype": "uint8", "shape": [10**9], "nbytes": 10**9}
        sender.sendall(frame({"v": 1, "type": "infer", "arrays": [huge]}))
        with pytest.raises(ProtocolError, match=f"exceeds the limit of {MAX_MESSAGE_BYTES} bytes"):
            recv_message(receiver)


def test_a_clean_hang_up_is_connection_closed_but_a_cut_message_is_not():
    sender, receiver = socket.socketpair()
    sender.close()
    with receiver, pytest.raises(ConnectionClosed):
        recv_message(receiver)
    sender, receiver = socket.socketpair()
    with receiver:
        sender.sendall(encode("health")[:-3])
        sender.close()
        with pytest.raises(ConnectionError, match="in the middle of a message") as raised:
            recv_message(receiver)
        assert not isinstance(raised.value, ConnectionClosed)


# ── The server ──────────────────────────────────────────────────────────────────────────────


def test_infer_returns_the_policys_exact_chunk_with_its_timings(socket_path):
    policy = DummyPolicy(delay_s=0.02)
    sent = observation()
    with serving(policy, socket_path) as client:
        result = client.infer(sent, INSTRUCTION)
    expected = policy.predict_chunk(sent, INSTRUCTION)
    assert result.chunk.dtype == np.float32 and result.chunk.shape == (10, 6)
    assert np.array_equal(result.chunk, expected)
    assert result.compute_ms >= 20 and result.round_trip_ms >= result.compute_ms
    assert result.transport_ms == pytest.approx(result.round_trip_ms - result.compute_ms)


def test_health_and_features_describe_the_served_policy(client):
    health = client.health()
    assert {key: health[key] for key in ("status", "protocol", "policy", "chunk_size")} == {
        "status": "ok", "protocol": 1, "policy": "dummy", "chunk_size": 10}
    assert health["uptime_s"] >= 0
    assert client.features() == DummyPolicy().features


def test_no_pickle_is_involved_anywhere(client, monkeypatch):
    import pickle

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


def test_the_unix_socket_is_owner_only(server):
    assert stat.S_IMODE(os.stat(server.socket_path).st_mode) == 0o600


def test_an_oversized_header_is_refused_and_the_server_serves_on(server):
    message = refused_then_hung_up(server.socket_path, struct.pack(">I", MAX_HEADER_BYTES + 1))
    assert f"header of {MAX_HEADER_BYTES + 1} bytes exceeds the limit of {MAX_HEADER_BYTES}" in message
    assert_serves_new_clients(server)


def test_an_oversized_body_is_refused_and_the_server_serves_on(server):
    huge = {"name": "front", "dtype": "uint8", "shape": [480, 640, 3, 100], "nbytes": 480 * 640 * 3 * 100}
    message = refused_then_hung_up(server.socket_path, frame({"v": 1, "type": "infer", "arrays": [huge]}))
    assert f"exceeds the limit of {MAX_MESSAGE_BYTES} bytes" in message
    assert_serves_new_clients(server)


@pytest.mark.parametrize("garbage, problem", [
    (b"GET / HTTP/1.1\r\nHost: robot\r\n\r\n", "exceeds the limit"),  # "GET " read as a length: 1.2 GB
    (struct.pack(">I", 8) + b"not json", "bad JSON"),
    (struct.pack(">I", 4) + b"\xff\xfe\xfd\xfc", "bad JSON"),
    (frame([1, 2, 3]), "not a course_lib.deploy message"),
    (frame({"v": 1, "type": "infer"}), "needs a string 'type' and a list 'arrays'"),
])
def test_garbage_is_refused_and_the_server_serves_on(server, garbage, problem):
    assert problem in refused_then_hung_up(server.socket_path, garbage)
    assert_serves_new_clients(server)


def test_a_wrong_protocol_version_names_both_versions(server):
    message = refused_then_hung_up(server.socket_path, frame({"v": 2, "type": "health", "arrays": []}))
    assert "client speaks v2, server v1: upgrade" in message


def test_an_unknown_request_is_refused_and_the_connection_stays_usable(server):
    with raw_connection(server.socket_path) as connection:
        send_message(connection, "shutdown")
        reply = recv_message(connection)
        assert reply.kind == "error" and "unknown request type 'shutdown'" in reply.fields["message"]
        assert "health, features, infer" in reply.fields["message"]
        send_message(connection, "infer", {}, observation())
        assert "needs an 'instruction' string" in recv_message(connection).fields["message"]
        send_message(connection, "health")
        assert recv_message(connection).fields["status"] == "ok"


@pytest.mark.parametrize("change, expected_words", [
    ({"front": observation((480, 640, 3))["front"]},
     ["'front' has shape (480, 640, 3), the policy expects (96, 128, 3): resize the camera frames"]),
    ({"front": None}, ["'front' is missing", "front uint8 (96, 128, 3)"]),
    ({"state": np.zeros(6)}, ["'state' is float64, the policy expects float32"]),
    ({"wrist": observation()["front"]}, ["'wrist' is not used by the policy"]),
])
def test_an_observation_that_does_not_fit_is_refused_with_what_the_policy_expects(client, change, expected_words):
    sent = {name: array for name, array in {**observation(), **change}.items() if array is not None}
    with pytest.raises(ServerError) as refused:
        client.infer(sent, INSTRUCTION)
    for words in expected_words:
        assert words in str(refused.value)
    assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


def test_a_policy_that_raises_is_reported_and_the_server_serves_on(socket_path):
    with serving(FailingPolicy(), socket_path) as client:
        with pytest.raises(ServerError, match="infer failed: RuntimeError: the model's weights are on another disk"):
            client.infer(observation(), INSTRUCTION)
        assert client.health()["status"] == "ok"


def test_non_finite_actions_are_an_error_not_actions(socket_path):
    with serving(NaNPolicy(), socket_path) as client:
        with pytest.raises(ServerError, match="1 non-finite actions"):
            client.infer(observation(), INSTRUCTION)


def test_check_features_lists_every_difference(client):
    assert client.check_features(features_of(observation())) == DummyPolicy().features
    provided = features_of({"state": np.zeros(7, np.float32), "wrist": observation()["front"]})
    with pytest.raises(ValueError) as mismatch:
        client.check_features(provided)
    for words in ("'front' is missing", "'wrist' is not used", "'state' has shape (7,), the policy expects (6,)"):
        assert words in str(mismatch.value)


def test_a_stuck_client_does_not_hold_up_the_others(server):
    with raw_connection(server.socket_path) as stuck:
        stuck.sendall(encode("infer", {"instruction": INSTRUCTION}, observation())[:100])  # and never the rest
        with PolicyClient(socket_path=server.socket_path, timeout_s=2.0) as other:
            assert other.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


# ── Where it listens ────────────────────────────────────────────────────────────────────────


def test_listening_beyond_loopback_needs_a_token():
    with pytest.raises(ValueError, match="puts the policy server on the network.*token"):
        PolicyServer(DummyPolicy(), tcp="0.0.0.0:0")
    PolicyServer(DummyPolicy(), tcp="0.0.0.0:0", token=TOKEN).close()


def test_over_tcp_with_a_token_only_the_right_token_is_answered():
    sent = observation()
    with PolicyServer(DummyPolicy(), tcp="127.0.0.1:0", token=TOKEN).start() as server:
        with PolicyClient(tcp=server.tcp_address, token=TOKEN) as client:
            chunk = client.infer(sent, INSTRUCTION).chunk
        assert np.array_equal(chunk, DummyPolicy().predict_chunk(sent, INSTRUCTION))
        with PolicyClient(tcp=server.tcp_address, token="guess") as client:
            with pytest.raises(ServerError, match="wrong token"):
                client.health()
        with PolicyClient(tcp=server.tcp_address) as client, pytest.raises(ServerError, match="requires a token"):
            client.health()


def test_a_second_server_on_a_live_socket_is_refused_a_stale_socket_replaced(server, short_dir):
    with pytest.raises(ValueError, match="another server is already listening"):
        PolicyServer(DummyPolicy(), socket_path=server.socket_path)
    stale = short_dir / "stale.sock"
    left_over = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    left_over.bind(str(stale))
    left_over.close()  # a killed server leaves its file behind like this
    PolicyServer(DummyPolicy(), socket_path=stale).close()
    (short_dir / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="is not a socket"):
        PolicyServer(DummyPolicy(), socket_path=short_dir / "notes.txt")


# ── A server that goes away ─────────────────────────────────────────────────────────────────


def test_a_closed_server_is_unavailable_and_the_same_client_reconnects_to_its_successor(socket_path):
    client = PolicyClient(socket_path=socket_path, timeout_s=1.0)
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        assert client.health()["status"] == "ok"
    start = time.perf_counter()
    with pytest.raises(ServerUnavailable, match=f"cannot reach the policy server at unix socket {socket_path}"):
        client.health()
    assert time.perf_counter() - start < 1.0
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
    client.close()


def test_a_server_too_slow_for_the_timeout_is_unavailable_within_it(socket_path):
    with PolicyServer(DummyPolicy(delay_s=1.0), socket_path=socket_path).start():
        with PolicyClient(socket_path=socket_path, timeout_s=0.2) as client:
            start = time.perf_counter()
            with pytest.raises(ServerUnavailable, match="did not answer within 0.2 s"):
                client.infer(observation(), INSTRUCTION)
            assert time.perf_counter() - start < 0.8


def start_cli_server(socket_path: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "course_lib.deploy.server", "--kind", "dummy", "--socket", str(socket_path)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    ready = threading.Timer(60, process.kill)  # a server that never prints must not hang the test
    ready.start()
    line = process.stdout.readline()
    ready.cancel()
    assert f"on unix socket {socket_path}" in line, line
    return process


def test_the_cli_serves_until_killed_and_a_new_one_takes_over_the_stale_socket(socket_path):
    client = PolicyClient(socket_path=socket_path, timeout_s=2.0)
    first = start_cli_server(socket_path)
    try:
        assert client.health()["policy"] == "dummy"
    finally:
        first.kill()
        first.wait()
    assert socket_path.exists()  # killed: no chance to clean up
    with pytest.raises(ServerUnavailable):
        client.health()
    second = start_cli_server(socket_path)
    try:
        assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
    finally:
        second.kill()
        second.wait()
        client.close()


def test_cli_errors_are_one_line(capsys):
    from course_lib import cli

    assert cli.run(server_module.main, ["--kind", "dummy", "--tcp", "0.0.0.0:0"]) == 2
    assert capsys.readouterr().err.startswith("error: listening on 0.0.0.0 puts the policy server on the network")


def test_an_unknown_policy_kind_lists_the_kinds():
    with pytest.raises(ValueError, match="unknown policy kind 'gpt'; kinds: act, vla, dummy"):
        load_chunk_policy("gpt")


# ── A real checkpoint ───────────────────────────────────────────────────────────────────────


def test_a_tiny_act_checkpoint_is_served_with_its_own_features(tmp_path, socket_path):
    from dataset_fixtures import make_synthetic_dataset

    from course_lib import train as training

    root = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, n_frames=32)
    config = training.preset("smoke", "act", root, tmp_path / "run", steps=2, eval_every=2, device="cpu",
                             features=("observation.state", "observation.images.front"), min_val_frames=10)
    training.train(config)
    policy = LeRobotChunkPolicy(tmp_path / "run/checkpoints/last/pretrained_model")
    assert policy.name == "act"
    assert policy.features == {"state": {"dtype": "float32", "shape": [6]},
                               "front": {"dtype": "uint8", "shape": [96, 128, 3]}}
    with serving(policy, socket_path, timeout_s=60) as client:
        client.check_features(features_of(observation()))
        chunk = client.infer(observation(), INSTRUCTION).chunk
    assert chunk.shape == (policy.chunk_size, 6) and np.isfinite(chunk).all()
