"""The policy server over gRPC: the course's messages as call bodies, the same checks, the same errors."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from course_lib.deploy.client import ServerError, ServerUnavailable
from course_lib.deploy.grpc_transport import METHOD_PATH, GrpcPolicyClient, GrpcPolicyServer
from course_lib.deploy.policies import DummyPolicy, features_of
from course_lib.deploy.protocol import MAX_MESSAGE_BYTES, ProtocolError, decode, encode
from course_lib.deploy.robot_client import run_episode
from course_lib.deploy.robots import SimRobot
from course_lib.sim import task_for

INSTRUCTION = task_for("red")
TOKEN = "a-shared-token-of-31-characters"  # a server refuses a token shorter than 16 characters


@pytest.fixture
def socket_path():
    """A short path: pytest's ``tmp_path`` can exceed the 107 bytes a socket path may have."""
    with tempfile.TemporaryDirectory(prefix="deploy-grpc-") as folder:
        yield Path(folder) / "policy.sock"


@pytest.fixture
def server(socket_path: Path):
    with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path).start() as served:
        yield served


@pytest.fixture
def client(server: GrpcPolicyServer):
    with GrpcPolicyClient(socket_path=server.socket_path, timeout_s=5.0) as connected:
        yield connected


def observation(image_shape: tuple[int, ...] = (96, 128, 3)) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"state": rng.uniform(-90, 90, 6).astype(np.float32),
            "front": rng.integers(0, 256, image_shape, dtype=np.uint8)}


def raw_call(socket_path: Path, body: bytes) -> bytes:
    """``body`` as the whole of one call, sent as a client that skips ``encode`` would (no size limit)."""
    with grpc.insecure_channel(f"unix:{socket_path}") as channel:
        return channel.unary_unary(METHOD_PATH)(body, timeout=5.0)


def assert_serves(socket_path: Path) -> None:
    with GrpcPolicyClient(socket_path=socket_path, timeout_s=5.0) as fresh:
        assert fresh.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


class NaNPolicy(DummyPolicy):
    def predict_chunk(self, observation, instruction):
        chunk = super().predict_chunk(observation, instruction)
        chunk[3, 1] = np.nan
        return chunk


# ── Whole messages ──────────────────────────────────────────────────────────────────────────


def test_decode_reads_back_what_encode_wrote_and_refuses_missing_or_extra_bytes():
    sent = observation()
    data = encode("infer", {"instruction": INSTRUCTION, "n": 3}, sent)
    received = decode(data)
    assert received.kind == "infer" and received.fields == {"instruction": INSTRUCTION, "n": 3}
    for name, array in sent.items():
        assert received.arrays[name].dtype == array.dtype and np.array_equal(received.arrays[name], array)
    assert received.arrays["front"].flags.writeable
    with pytest.raises(ProtocolError, match=f"announces {len(data)} bytes but {len(data) - 1} arrived"):
        decode(data[:-1])
    with pytest.raises(ProtocolError, match=f"announces {len(data)} bytes but {len(data) + 1} arrived"):
        decode(data + b"\0")
    with pytest.raises(ProtocolError, match="but 30 arrived: it was cut short"):
        decode(data[:30])  # inside the header: said so, not "bad JSON"
    with pytest.raises(ProtocolError, match="shorter than its 4-byte length prefix"):
        decode(b"\0\0")


# ── Round trips ─────────────────────────────────────────────────────────────────────────────


def test_health_features_and_infer_over_a_unix_socket(socket_path):
    policy = DummyPolicy(delay_s=0.02)
    sent = observation()
    with GrpcPolicyServer(policy, socket_path=socket_path).start() as server:
        with GrpcPolicyClient(socket_path=socket_path, timeout_s=5.0) as client:
            health, features = client.health(), client.features()
            result = client.infer(sent, INSTRUCTION)
    assert server.where == f"unix socket {socket_path} over gRPC"
    assert health["status"] == "ok" and health["policy"] == "dummy" and health["chunk_size"] == 10
    assert features == policy.features
    assert np.array_equal(result.chunk, policy.predict_chunk(sent, INSTRUCTION))
    assert result.compute_ms >= 20 and result.round_trip_ms >= result.compute_ms
    assert not socket_path.exists()  # close() removed it


def test_the_unix_socket_is_owner_only_and_the_umask_is_restored(socket_path):
    umask = os.umask(0o022)  # the usual one: without care, the socket file would be 0o755
    try:
        with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path):
            assert stat.S_IMODE(os.stat(socket_path).st_mode) == 0o600  # before start(): it already listens
            assert os.umask(0o022) == 0o022
    finally:
        os.umask(umask)


def test_over_tcp_loopback_on_a_port_the_system_chooses():
    with GrpcPolicyServer(DummyPolicy(), tcp="127.0.0.1:0", token=TOKEN).start() as server:
        host, port = server.tcp_address
        assert host == "127.0.0.1" and port > 0
        with GrpcPolicyClient(tcp=f"127.0.0.1:{port}", token=TOKEN, timeout_s=5.0) as client:
            assert client.health()["status"] == "ok"
            assert client.check_features(features_of(observation())) == DummyPolicy().features
            assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
        with pytest.raises(ValueError, match=f"cannot listen on tcp 127.0.0.1:{port}"):  # taken, not shared
            GrpcPolicyServer(DummyPolicy(), tcp=("127.0.0.1", port), token=TOKEN)


# ── Refusals ────────────────────────────────────────────────────────────────────────────────


def test_an_observation_that_does_not_fit_is_a_server_error_that_names_the_fix(client):
    with pytest.raises(ServerError, match=r"'front' has shape \(480, 640, 3\).*resize the camera frames"):
        client.infer(observation((480, 640, 3)), INSTRUCTION)
    with pytest.raises(ValueError, match="'front' is missing"):
        client.check_features(features_of({"state": observation()["state"]}))
    assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


def test_non_finite_actions_are_refused_and_the_server_serves_on(socket_path):
    with GrpcPolicyServer(NaNPolicy(), socket_path=socket_path).start():
        with GrpcPolicyClient(socket_path=socket_path, timeout_s=5.0) as client:
            with pytest.raises(ServerError, match="1 non-finite actions"):
                client.infer(observation(), INSTRUCTION)
            assert client.health()["status"] == "ok"


@pytest.mark.parametrize("body, problem", [
    (np.random.default_rng(0).bytes(200), "exceeds the limit"),  # its first 4 bytes read as a length
    (b'\0\0\0\x08not json', "bad JSON"),
    (encode("infer", {"instruction": INSTRUCTION}, observation())[:-100], "it was cut short"),
])
def test_a_malformed_body_is_answered_with_an_error_and_the_next_request_succeeds(server, body, problem):
    reply = decode(raw_call(server.socket_path, body))
    assert reply.kind == "error" and reply.fields["message"].startswith("bad message:")
    assert problem in reply.fields["message"]
    assert_serves(server.socket_path)


def test_an_oversized_body_is_refused_by_grpc_and_the_server_serves_on(server):
    with pytest.raises(grpc.RpcError) as refused:
        raw_call(server.socket_path, bytes(MAX_MESSAGE_BYTES + 1))
    assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert_serves(server.socket_path)


def test_listening_beyond_loopback_needs_a_token():
    with pytest.raises(ValueError, match="puts the policy server on the network.*token"):
        GrpcPolicyServer(DummyPolicy(), tcp="0.0.0.0:0")
    GrpcPolicyServer(DummyPolicy(), tcp="0.0.0.0:0", token=TOKEN).close()


def test_only_the_right_token_is_answered():
    with GrpcPolicyServer(DummyPolicy(), tcp="127.0.0.1:0", token=TOKEN).start() as server:
        with GrpcPolicyClient(tcp=server.tcp_address, token=TOKEN) as client:
            assert client.health()["status"] == "ok"
        with GrpcPolicyClient(tcp=server.tcp_address, token="guess") as client:
            with pytest.raises(ServerError, match="wrong token"):
                client.health()
        with GrpcPolicyClient(tcp=server.tcp_address) as client, pytest.raises(ServerError, match="requires a token"):
            client.health()


def test_a_live_socket_and_a_too_long_path_are_refused(server):
    with pytest.raises(ValueError, match="another server is already listening"):
        GrpcPolicyServer(DummyPolicy(), socket_path=server.socket_path)
    with pytest.raises(ValueError, match="longer than a Unix socket allows"):
        GrpcPolicyServer(DummyPolicy(), socket_path="/tmp/" + "x" * 120)
    assert_serves(server.socket_path)


# ── A server that goes away ─────────────────────────────────────────────────────────────────


def test_a_stopped_server_is_unavailable_and_the_same_client_reaches_its_successor(socket_path):
    client = GrpcPolicyClient(socket_path=socket_path, timeout_s=1.0)
    with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path).start():
        assert client.health()["status"] == "ok"
    with pytest.raises(ServerUnavailable, match="is it running.*--transport grpc"):
        client.health()
    with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path).start():
        start = time.perf_counter()
        assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
        assert time.perf_counter() - start < 2.0  # no reconnect backoff to wait out
    client.close()


def test_a_server_too_slow_for_the_deadline_is_unavailable(socket_path):
    with GrpcPolicyServer(DummyPolicy(delay_s=1.0), socket_path=socket_path).start():
        with GrpcPolicyClient(socket_path=socket_path, timeout_s=0.2) as client:
            with pytest.raises(ServerUnavailable, match="did not answer within 0.2 s"):
                client.infer(observation(), INSTRUCTION)


# ── The control loop and the command line ───────────────────────────────────────────────────


def test_the_control_loop_drives_the_sim_robot_through_grpc(client):
    robot = SimRobot(seed=0, cube_color="red", real_time=False)
    try:
        result = run_episode(client, robot, INSTRUCTION, seconds=1.0, stop_on_success=False)
    finally:
        robot.close()
    assert result.ticks == 30 and result.server_down_ticks == 0
    assert len(result.trace.arrivals) >= 2 and result.ticks - result.holds >= 10


def test_the_cli_serves_grpc_until_interrupted(socket_path):
    command = [sys.executable, "-m", "course_lib.deploy.server", "--transport", "grpc", "--kind", "dummy",
               "--socket", str(socket_path)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    ready = threading.Timer(60, process.kill)  # a server that never prints must not hang the test
    ready.start()
    try:
        line = process.stdout.readline()
        assert f"on unix socket {socket_path} over gRPC" in line, line
        with GrpcPolicyClient(socket_path=socket_path, timeout_s=5.0) as client:
            assert client.health()["policy"] == "dummy"
        process.send_signal(signal.SIGINT)
        assert process.wait(30) == 0
    finally:
        ready.cancel()
        process.kill()
        process.wait()
    assert not socket_path.exists()

