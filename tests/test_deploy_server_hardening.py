"""The policy server under abuse: overload, unauthenticated peers, impostors, hostile JSON, bad observations.

Every test checks what happens (a reply, a hang-up, what was allocated, what was logged), never how fast:
deadlines are generous, so a busy machine makes a test slower, not red.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import grpc
import numpy as np
import pytest

from course_lib.deploy import admission, grpc_transport
from course_lib.deploy.client import PolicyClient, ServerBusy, ServerError, ServerUnavailable, UntrustedServer
from course_lib.deploy.grpc_transport import METHOD_PATH, GrpcPolicyClient, GrpcPolicyServer
from course_lib.deploy.listening import MIN_TOKEN_CHARS
from course_lib.deploy.policies import ANY_SIZE, DummyPolicy
from course_lib.deploy.protocol import (
    ConnectionClosed, ProtocolError, decode, encode, recv_message, send_message,
)
from course_lib.deploy.server import PolicyServer
from course_lib.deploy.service import LOGGER_NAME

INSTRUCTION = "pick the red cube and place it in the bin"
TOKEN = "a-shared-token-of-31-characters"
PATIENCE_S = 60.0
"""How long a test waits for something that should happen at once: only a broken server reaches it."""


# ── Helpers ─────────────────────────────────────────────────────────────────────────────────


class GatedPolicy(DummyPolicy):
    """A dummy that computes only once ``gate`` is open, and counts the requests that reached it."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.gate, self.entered, self.calls = threading.Event(), threading.Event(), 0

    def predict_chunk(self, observation, instruction):
        self.calls += 1
        self.entered.set()
        assert self.gate.wait(PATIENCE_S), "the test never opened the gate"
        return super().predict_chunk(observation, instruction)


class CountingPolicy(DummyPolicy):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.calls = 0

    def predict_chunk(self, observation, instruction):
        self.calls += 1
        return super().predict_chunk(observation, instruction)


class FailingPolicy(DummyPolicy):
    def predict_chunk(self, observation, instruction):
        raise RuntimeError("the model's weights are on another disk")


def observation(image_shape: tuple[int, ...] = (96, 128, 3)) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"state": rng.uniform(-90, 90, 6).astype(np.float32),
            "front": rng.integers(0, 256, image_shape, dtype=np.uint8)}


def frame_bytes(header_text: bytes) -> bytes:
    return struct.pack(">I", len(header_text)) + header_text


def wait_until(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + PATIENCE_S
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting until {what}"
        time.sleep(0.01)


def unix_connection(path: Path) -> socket.socket:
    connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    connection.settimeout(PATIENCE_S)
    connection.connect(str(path))
    return connection


def in_thread(target: Callable[[], object]) -> tuple[threading.Thread, list]:
    """Run ``target`` on a thread; the list gets its result or the exception it raised."""
    outcome: list = []

    def run():
        try:
            outcome.append(target())
        except Exception as error:  # handed to the test, which checks it
            outcome.append(error)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, outcome


def infer_once(socket_path: Path, client_class: type = PolicyClient):
    """One infer request from a client of its own, closed after."""
    with client_class(socket_path, timeout_s=PATIENCE_S) as client:
        return client.infer(observation(), INSTRUCTION)


def deep_json(depth: int = 30_000) -> bytes:
    return b'{"v": 1, "type": "health", "arrays": [], "x": ' + b"[" * depth + b"]" * depth + b"}"


# ── 1. Overload ─────────────────────────────────────────────────────────────────────────────


def test_a_request_beyond_the_line_is_told_busy_at_once_and_the_line_is_answered(socket_path, monkeypatch):
    monkeypatch.setattr(admission, "MAX_WAITING", 1)
    policy = GatedPolicy()
    with PolicyServer(policy, socket_path=socket_path).start() as server:
        computing, computed = in_thread(lambda: infer_once(socket_path))
        assert policy.entered.wait(PATIENCE_S)
        waiting, waited = in_thread(lambda: infer_once(socket_path))
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as watcher:
            wait_until(lambda: watcher.health()["waiting"] == 1, "the second request waits in line")
            with pytest.raises(ServerBusy, match="is busy: 1 requests already wait for the model: retry"):
                watcher.infer(observation(), INSTRUCTION)
            assert watcher.health()["status"] == "ok"  # health never queues behind the model
        policy.gate.set()
        for thread in (computing, waiting):
            thread.join(PATIENCE_S)
        assert [result.chunk.shape for result in computed + waited] == [(10, 6), (10, 6)]
        assert server.policy.calls == 2


def test_a_request_that_would_wait_past_its_clients_timeout_is_told_busy_before_it(socket_path):
    policy = GatedPolicy()
    with PolicyServer(policy, socket_path=socket_path).start():
        computing, _ = in_thread(lambda: infer_once(socket_path))
        assert policy.entered.wait(PATIENCE_S)
        try:
            with PolicyClient(socket_path, timeout_s=0.5) as impatient, pytest.raises(ServerBusy) as refused:
                impatient.infer(observation(), INSTRUCTION)
            assert "would not answer within the client's timeout" in str(refused.value)
        finally:
            policy.gate.set()
            computing.join(PATIENCE_S)
    assert policy.calls == 1


def test_a_request_whose_client_hung_up_is_dropped_before_the_model_sees_it(socket_path):
    policy = GatedPolicy()
    with PolicyServer(policy, socket_path=socket_path).start():
        computing, _ = in_thread(lambda: infer_once(socket_path))
        assert policy.entered.wait(PATIENCE_S)
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as watcher:
            with unix_connection(socket_path) as leaving:  # no timeout_s sent: it would wait as long as it takes
                send_message(leaving, "infer", {"instruction": INSTRUCTION}, observation())
                wait_until(lambda: watcher.health()["waiting"] == 1, "the request waits in line")
            policy.gate.set()  # the model's next turn goes to a client that is gone
            computing.join(PATIENCE_S)
            assert watcher.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
    assert policy.calls == 2  # the first request and the watcher's; not the abandoned one


def test_a_burst_of_connections_is_queued_by_the_kernel_not_refused(socket_path):
    with PolicyServer(DummyPolicy(), socket_path=socket_path) as server:  # not accepting yet: all must queue
        burst = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(50)]
        try:
            for connection in burst:
                connection.setblocking(False)
                connection.connect(str(socket_path))  # BlockingIOError once the listen backlog is full
            server.start()
            for connection in burst:
                connection.setblocking(True)
                connection.settimeout(PATIENCE_S)
                send_message(connection, "health")
                assert recv_message(connection).fields["status"] == "ok"
        finally:
            for connection in burst:
                connection.close()


def test_a_full_connection_queue_is_busy_for_the_client_not_unreachable(socket_path):
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # a server that never accepts
    listener.bind(str(socket_path))
    listener.listen(0)
    queued = []
    try:
        while True:  # fill its queue of new connections
            connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            connection.setblocking(False)
            queued.append(connection)
            try:
                connection.connect(str(socket_path))
            except BlockingIOError:
                break
        with PolicyClient(socket_path, timeout_s=0.3) as client, pytest.raises(ServerBusy, match="no new connection"):
            client.health()
    finally:
        for connection in queued:
            connection.close()
        listener.close()


def test_connections_beyond_the_limit_are_told_busy(socket_path, monkeypatch):
    monkeypatch.setattr(admission, "MAX_CONNECTIONS", 2)
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        held = [PolicyClient(socket_path, timeout_s=PATIENCE_S) for _ in range(2)]
        for client in held:
            client.health()  # connected, and staying so
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as one_more:
            with pytest.raises(ServerBusy, match="2 clients are connected already"):
                one_more.health()
            held.pop().close()
            wait_until(lambda: _answers(one_more), "a connection is free again")
        for client in held:
            client.close()


def _answers(client: PolicyClient) -> bool:
    try:
        return client.health()["status"] == "ok"
    except ServerUnavailable:
        return False


def test_grpc_calls_beyond_the_workers_are_busy(socket_path, monkeypatch):
    monkeypatch.setattr(grpc_transport, "WORKER_THREADS", 1)
    policy = GatedPolicy()
    with GrpcPolicyServer(policy, socket_path=socket_path).start():
        computing, computed = in_thread(lambda: infer_once(socket_path, GrpcPolicyClient))
        assert policy.entered.wait(PATIENCE_S)
        try:
            with GrpcPolicyClient(socket_path, timeout_s=PATIENCE_S) as client, pytest.raises(ServerBusy):
                client.health()
        finally:
            policy.gate.set()
            computing.join(PATIENCE_S)
    assert computed[0].chunk.shape == (10, 6)


# ── 2. Nothing allocated, and nothing held, for an unauthenticated or silent peer ───────────


def _announcing_header(**fields) -> bytes:
    """A header that announces an infer request's 30 MiB payload, which never follows."""
    huge = {"name": "front", "dtype": "uint8", "shape": [30 * 1024 * 1024], "nbytes": 30 * 1024 * 1024}
    return frame_bytes(json.dumps({"v": 1, "type": "infer", "instruction": INSTRUCTION, **fields,
                                   "arrays": [huge]}).encode())


@pytest.mark.parametrize("fields, refusal", [({}, "requires a token"), ({"token": "a guess"}, "wrong token")])
def test_without_the_token_the_server_hangs_up_before_reading_the_payload(fields, refusal):
    with PolicyServer(DummyPolicy(), tcp="127.0.0.1:0", token=TOKEN).start() as server:
        with socket.create_connection(server.tcp_address, timeout=PATIENCE_S) as connection:
            connection.sendall(_announcing_header(**fields))  # and not one byte of what it announces
            reply = recv_message(connection)
            with pytest.raises(ConnectionClosed):
                recv_message(connection)
    assert reply.kind == "error" and refusal in reply.fields["message"]


def test_a_message_that_announces_more_than_it_sends_costs_only_what_it_sent():
    sender, receiver = socket.socketpair()
    with sender, receiver:
        receiver.settimeout(PATIENCE_S)
        sender.sendall(_announcing_header() + bytes(1000))
        sender.shutdown(socket.SHUT_WR)
        tracemalloc.start()
        try:
            with pytest.raises(ConnectionError, match="in the middle of a message"):
                recv_message(receiver)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    assert peak < 4 * 1024 * 1024  # far below the 30 MiB announced


@pytest.mark.parametrize("setting, sent", [
    ("FIRST_REQUEST_TIMEOUT_S", b""),  # connects and says nothing
    ("MESSAGE_TIMEOUT_S", encode("health")[:6]),  # begins a message and never finishes it
])
def test_a_silent_or_trickling_connection_is_closed(socket_path, monkeypatch, setting, sent):
    monkeypatch.setattr(admission, setting, 0.2)
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        with unix_connection(socket_path) as connection:
            connection.sendall(sent)
            assert connection.recv(1) == b""  # the server hung up (a server that waited on would time this out)


def test_a_quiet_connection_is_closed_and_the_client_reconnects_unseen(socket_path, monkeypatch):
    monkeypatch.setattr(admission, "IDLE_TIMEOUT_S", 0.2)
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start() as server:
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client:
            assert client.health()["status"] == "ok"
            wait_until(lambda: not server._connections, "the server closes the quiet connection")
            assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


# ── 3. Who listens ──────────────────────────────────────────────────────────────────────────


def test_a_client_refuses_a_server_that_runs_as_another_user(socket_path):
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        with PolicyClient(socket_path, server_uid=os.getuid() + 1) as client:
            with pytest.raises(UntrustedServer, match=f"runs as uid {os.getuid()}, not uid {os.getuid() + 1}"):
                client.health()
    with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path).start():
        with GrpcPolicyClient(socket_path, server_uid=os.getuid() + 1) as client:
            with pytest.raises(UntrustedServer, match="is not your policy server"):
                client.health()


IMPOSTOR = """
import os, socket, sys
listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
listener.bind(sys.argv[1])
os.chmod(sys.argv[1], 0o777)
listener.listen(8)
print("ready", flush=True)
reply = bytes.fromhex(sys.argv[2])
while True:
    connection, _ = listener.accept()
    connection.recv(1 << 20)
    connection.sendall(reply)
    connection.close()
"""


NOBODY = 65534


def start_as_nobody(arguments: list[str]) -> subprocess.Popen:
    """A Python process of user ``nobody``: this venv's interpreter if that user may run it, else the system's."""
    for python in (sys.executable, "/usr/bin/python3"):
        try:
            return subprocess.Popen([python, *arguments], user=NOBODY, stdout=subprocess.PIPE, text=True)
        except (PermissionError, FileNotFoundError):
            continue
    pytest.skip(f"no Python interpreter that user {NOBODY} may run")


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0, reason="starting another user's process needs root")
def test_an_impostor_of_another_user_on_the_path_is_refused_by_client_and_server():
    shared = Path(tempfile.mkdtemp(prefix="deploy-shared-"))
    shared.chmod(0o1777)  # like /tmp: anyone may create a file there
    path = shared / "policy.sock"
    fake = encode("health", {"status": "ok", "protocol": 1, "policy": "dummy", "chunk_size": 10, "uptime_s": 0.0})
    impostor = start_as_nobody(["-c", IMPOSTOR, str(path), fake.hex()])
    try:
        assert impostor.stdout.readline().strip() == "ready"
        with PolicyClient(path, timeout_s=PATIENCE_S) as client, pytest.raises(UntrustedServer, match=f"runs as uid {NOBODY}"):
            client.health()
        with pytest.raises(ValueError, match=f"socket of another user .uid {NOBODY}.*folder only you can write"):
            PolicyServer(DummyPolicy(), socket_path=path)
    finally:
        impostor.kill()
        impostor.wait()
        path.unlink(missing_ok=True)
        shared.rmdir()


@pytest.mark.parametrize("server_class", [PolicyServer, GrpcPolicyServer])
def test_tcp_on_loopback_needs_a_token_too(server_class):
    with pytest.raises(ValueError, match="without a token would answer every user and program of this machine"):
        server_class(DummyPolicy(), tcp="127.0.0.1:0")


# ── 4. Hostile JSON ─────────────────────────────────────────────────────────────────────────


def test_deeply_nested_json_is_a_bad_message_not_a_dropped_connection(socket_path, caplog):
    with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
        with unix_connection(socket_path) as connection:
            connection.sendall(frame_bytes(deep_json()))
            reply = recv_message(connection)
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client:
            assert client.health()["status"] == "ok"
    assert reply.kind == "error" and "nests lists or objects too deeply" in reply.fields["message"]
    assert not any(record.exc_info for record in caplog.records)
    with pytest.raises(ProtocolError, match="nests lists or objects too deeply"):
        decode(frame_bytes(deep_json()))
    nested: list = []
    for _ in range(100_000):
        nested = [nested]
    with pytest.raises(ProtocolError, match="not JSON"):
        encode("health", {"x": nested})


def test_deeply_nested_json_over_grpc_is_an_error_reply_not_unknown(socket_path):
    with GrpcPolicyServer(DummyPolicy(), socket_path=socket_path).start():
        with grpc.insecure_channel(f"unix:{socket_path}") as channel:
            reply = decode(channel.unary_unary(METHOD_PATH)(frame_bytes(deep_json()), timeout=PATIENCE_S))
    assert reply.kind == "error" and "nests lists or objects too deeply" in reply.fields["message"]


# ── 5. Bad observations ─────────────────────────────────────────────────────────────────────


@pytest.mark.parametrize("change, words", [
    ({"state": np.array([0, np.nan, 0, 0, 0, 0], np.float32)}, "'state' holds 1 NaN or infinite value: check"),
    ({"state": np.array([np.inf, -np.inf, 0, 0, 0, np.nan], np.float32)}, "'state' holds 3 NaN or infinite values"),
    ({"state": np.zeros(6, np.int64)}, "'state' is int64, the policy expects float32"),
    ({"state": np.zeros((6, 1), np.float32)}, "'state' has shape (6, 1), the policy expects (6,)"),
])
def test_a_bad_observation_is_refused_at_the_door_naming_its_key(socket_path, change, words):
    policy = CountingPolicy()
    with PolicyServer(policy, socket_path=socket_path).start():
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client:
            with pytest.raises(ServerError) as refused:
                client.infer({**observation(), **change}, INSTRUCTION)
            assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)
    assert words in str(refused.value)
    assert policy.calls == 1  # only the good observation reached the model


def test_an_empty_frame_is_refused_where_any_size_is_allowed(socket_path):
    policy = CountingPolicy()
    policy.features = {**policy.features, "front": {"dtype": "uint8", "shape": [ANY_SIZE, ANY_SIZE, 3]}}
    with PolicyServer(policy, socket_path=socket_path).start():
        with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client, pytest.raises(ServerError, match="'front' is empty"):
            client.infer(observation((0, 0, 3)), INSTRUCTION)
    assert policy.calls == 0


def test_client_errors_are_logged_once_per_kind_without_tracebacks(socket_path, caplog, monkeypatch):
    monkeypatch.setattr(admission, "LOG_INTERVAL_S", 1e9)  # one interval, however slow the machine
    nan_state = {**observation(), "state": np.full(6, np.nan, np.float32)}
    wrong_size = observation((48, 64, 3))
    with caplog.at_level(logging.WARNING, logger=LOGGER_NAME):
        with PolicyServer(DummyPolicy(), socket_path=socket_path).start():
            with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client:
                for sent in [nan_state, wrong_size] * 40:
                    with pytest.raises(ServerError):
                        client.infer(sent, INSTRUCTION)
            with unix_connection(socket_path) as connection:
                for _ in range(40):
                    send_message(connection, "shutdown")
                    assert "unknown request type" in recv_message(connection).fields["message"]
    lines = [record.getMessage() for record in caplog.records if record.name == LOGGER_NAME]
    assert len(lines) == 3 and not any(record.exc_info for record in caplog.records)
    assert "'state' holds 6 NaN" in lines[0] and "'front' has shape (48, 64, 3)" in lines[1]
    assert "unknown request type 'shutdown'" in lines[2]


def test_a_policy_that_keeps_raising_logs_its_traceback_once_not_each_time(socket_path, caplog, monkeypatch):
    monkeypatch.setattr(admission, "LOG_INTERVAL_S", 1e9)
    with caplog.at_level(logging.WARNING, logger=LOGGER_NAME):
        with PolicyServer(FailingPolicy(), socket_path=socket_path).start():
            with PolicyClient(socket_path, timeout_s=PATIENCE_S) as client:
                for _ in range(30):
                    with pytest.raises(ServerError, match="another disk"):
                        client.infer(observation(), INSTRUCTION)
    assert len([record for record in caplog.records if record.exc_info]) == 1


# ── 6. Addresses, tokens, folders, signals ──────────────────────────────────────────────────


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="this machine has no IPv6 loopback")
@pytest.mark.parametrize("address", ["[::1]:0", "::1:0"])
@pytest.mark.parametrize("server_class, client_class", [(PolicyServer, PolicyClient),
                                                        (GrpcPolicyServer, GrpcPolicyClient)])
def test_ipv6_loopback_is_served(address, server_class, client_class):
    with server_class(DummyPolicy(), tcp=address, token=TOKEN).start() as server:
        host, port = server.tcp_address
        assert host == "::1" and f"tcp [::1]:{port}" in server.where
        with client_class(tcp=f"[::1]:{port}", token=TOKEN, timeout_s=PATIENCE_S) as client:
            assert client.infer(observation(), INSTRUCTION).chunk.shape == (10, 6)


@pytest.mark.parametrize("token", ["x", " " * 40, "s3cret", "x" * (MIN_TOKEN_CHARS - 1)])
def test_a_short_or_blank_token_is_refused_with_how_to_make_one(token, socket_path):
    for where in ({"tcp": "0.0.0.0:0"}, {"socket_path": socket_path}):
        with pytest.raises(ValueError, match=f"at least {MIN_TOKEN_CHARS}.*secrets.token_urlsafe"):
            PolicyServer(DummyPolicy(), token=token, **where)
    PolicyServer(DummyPolicy(), tcp="0.0.0.0:0", token="x" * MIN_TOKEN_CHARS).close()


@pytest.mark.parametrize("server_class", [PolicyServer, GrpcPolicyServer])
def test_a_missing_socket_folder_is_named_with_the_fix(server_class, short_dir):
    missing = short_dir / "missing"
    with pytest.raises(ValueError, match=f"its folder {missing} does not exist.*mkdir -p -m 700 {missing}"):
        server_class(DummyPolicy(), socket_path=missing / "policy.sock")


@pytest.mark.parametrize("transport", ["course", "grpc"])
def test_sigterm_stops_the_server_and_removes_its_socket(socket_path, transport):
    command = [sys.executable, "-m", "course_lib.deploy.server", "--kind", "dummy", "--socket", str(socket_path),
               "--transport", transport]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    ready = threading.Timer(PATIENCE_S, process.kill)  # a server that never prints must not hang the test
    ready.start()
    try:
        assert f"on unix socket {socket_path}" in process.stdout.readline()
        process.send_signal(signal.SIGTERM)
        assert process.wait(PATIENCE_S) == 0
    finally:
        ready.cancel()
        process.kill()
        process.wait()
    assert not socket_path.exists()
