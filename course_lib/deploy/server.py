"""The policy in its own process: observations and an instruction in, a chunk of actions out.

Why a separate process: the model may need a GPU machine while the robot's control loop runs next to
the arm, and a crash or a slow step of the model must not take the control loop with it. The server
answers three requests (:mod:`course_lib.deploy.protocol` carries them):

=============  ==================================================================================
``health``     ``status`` ok, ``protocol`` version, ``policy`` name, ``chunk_size``, ``uptime_s``
``features``   the observation the policy needs: name -> dtype and shape
``infer``      ``instruction`` plus the observation's arrays -> ``chunk`` (chunk_size, 6), ``compute_ms``
=============  ==================================================================================

Anything wrong (an unknown request, a camera at the wrong size, a policy that raises or returns NaN)
is answered with an ``error`` message that says what and how to fix it; the server keeps serving. A
message that breaks the protocol gets an error too, and then its connection is closed, since the
stream is out of step. Each connection has its own thread, so a slow or broken client never holds up
the others; the model itself answers one request at a time.

Where it listens: a Unix socket (only its owner may connect: mode 0o600), or TCP on 127.0.0.1. TCP on
any other address reaches the network, so it needs a shared token that every request must carry. The
token proves who asks, it does not encrypt: across an untrusted network, use an SSH tunnel or a VPN.

    python -m course_lib.deploy.server --kind act --policy outputs/act/checkpoints/last/pretrained_model \\
        --socket /tmp/policy.sock

``--transport grpc`` carries the same messages as the bodies of gRPC calls instead
(:mod:`course_lib.deploy.grpc_transport`); what is answered, and how, is :class:`PolicyService`'s either way.
"""

from __future__ import annotations

import argparse
import hmac
import ipaddress
import logging
import os
import socket
import socketserver
import stat
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from course_lib import cli
from course_lib.deploy.policies import N_JOINTS, POLICY_KINDS, ChunkPolicy, load_chunk_policy, observation_problem
from course_lib.deploy.protocol import (
    PROTOCOL_VERSION, Message, ProtocolError, decode, describe_address, encode, parse_tcp_address, recv_message,
)
from course_lib.scheduling import normal_priority

MAX_SOCKET_PATH_BYTES = 107  # sockaddr_un holds 108 bytes, the last one a NUL
MAX_ERROR_CHARS = 2000  # an error reply stays far below the protocol's header limit
POLL_INTERVAL_S = 0.1  # how soon close() stops the accept loop
LINGER_S = 0.5  # after refusing a broken message: how long to wait for the client to read the refusal
TOKEN_ENVIRONMENT = "POLICY_SERVER_TOKEN"
TRANSPORTS = ("course", "grpc")

Reply = tuple[str, dict[str, Any], dict[str, np.ndarray]]

logger = logging.getLogger(__name__)


class BadRequest(ValueError):
    """The client asked for something wrong (its fault, not the policy's): answered, not logged."""


class _UnixServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True  # a client that never hangs up must not keep the server from exiting


class _TCPServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True  # a restarted server can listen again at once on the same port


class PolicyService:
    """What a policy server answers, whatever carries the requests: :class:`PolicyServer` (its own sockets) and
    :class:`~course_lib.deploy.grpc_transport.GrpcPolicyServer` (gRPC) check and refuse the very same things.
    """

    def __init__(self, policy: ChunkPolicy, token: str | None = None):
        self.policy, self.token = policy, token or None
        self.started = time.monotonic()
        self._handlers = {"health": self._health, "features": self._features, "infer": self._infer}
        self._policy_lock = threading.Lock()

    @property
    def policy_name(self) -> str:
        """``act``, ``smolvla``, ``vla``, ``dummy``…: a served policy need not have a ``name``, any object will do."""
        return getattr(self.policy, "name", type(self.policy).__name__)

    def answer_encoded(self, data: bytes) -> bytes:
        """The reply to one whole encoded request (a gRPC body); a broken one is refused, and the next read as usual."""
        try:
            request = decode(data, sender="client", receiver="server")
        except ProtocolError as error:
            return _error_reply(f"bad message: {error}")
        return self.answer(request)

    def answer(self, request: Message) -> bytes:
        """The encoded reply to one request; every failure becomes an ``error`` reply that names it."""
        try:
            return encode(*self._dispatch(request))
        except BadRequest as error:
            return _error_reply(str(error))
        except Exception as error:  # a bug in the policy (or here): reported, logged, and the server goes on
            logger.exception("a %r request failed", request.kind)
            return _error_reply(f"{request.kind} failed: {type(error).__name__}: {error}")

    def _dispatch(self, request: Message) -> Reply:
        self._check_token(request.fields)
        handler = self._handlers.get(request.kind)
        if handler is None:
            raise BadRequest(f"unknown request type {request.kind!r}; requests: {', '.join(self._handlers)}")
        return handler(request)

    def _check_token(self, fields: dict[str, Any]) -> None:
        if self.token is None:
            return
        given = fields.get("token")
        if not isinstance(given, str):
            raise BadRequest("this server requires a token: pass the shared token (PolicyClient(token=...))")
        if not hmac.compare_digest(given.encode(), self.token.encode()):  # same time for every wrong guess
            raise BadRequest("wrong token: use the token the server was started with")

    # ── Requests ────────────────────────────────────────────────────────────────────────────

    def _health(self, request: Message) -> Reply:
        return "health", {"status": "ok", "protocol": PROTOCOL_VERSION,
                          "policy": self.policy_name,
                          "chunk_size": self.policy.chunk_size,
                          "uptime_s": time.monotonic() - self.started}, {}

    def _features(self, request: Message) -> Reply:
        return "features", {"features": self.policy.features}, {}

    def _infer(self, request: Message) -> Reply:
        instruction = request.fields.get("instruction")
        if not isinstance(instruction, str):
            raise BadRequest("an infer request needs an 'instruction' string, e.g. "
                             "'pick the red cube and place it in the bin'")
        problem = observation_problem(request.arrays, self.policy.features)
        if problem:
            raise BadRequest(problem)
        with self._policy_lock:  # one model, one request at a time (a GPU would queue them anyway)
            start = time.perf_counter()
            chunk = self.policy.predict_chunk(request.arrays, instruction)
            compute_ms = (time.perf_counter() - start) * 1000
        return "infer", {"compute_ms": compute_ms}, {"chunk": self._checked_chunk(chunk)}

    def _checked_chunk(self, chunk: np.ndarray) -> np.ndarray:
        """The policy's chunk as float32, or an error: a robot must never receive NaN as a joint target."""
        chunk = np.asarray(chunk, dtype=np.float32)
        expected = (self.policy.chunk_size, N_JOINTS)
        if chunk.shape != expected:
            raise RuntimeError(f"the policy returned actions of shape {chunk.shape}, expected {expected}")
        non_finite = int(np.sum(~np.isfinite(chunk)))
        if non_finite:
            raise RuntimeError(f"the policy produced {non_finite} non-finite actions (NaN or inf); "
                               "none were sent to the robot")
        return chunk


class PolicyServer(PolicyService):
    """Serves one :class:`~course_lib.deploy.policies.ChunkPolicy` on a Unix socket or TCP.

    ``start()`` serves on a background thread, ``serve_forever()`` on the caller's; ``close()`` (or
    leaving a ``with`` block) stops both and hangs up on every connected client.
    """

    def __init__(self, policy: ChunkPolicy, socket_path: str | Path | None = None,
                 tcp: str | tuple[str, int] | None = None, token: str | None = None):
        self.socket_path, tcp_address = where_to_listen(socket_path, tcp)
        super().__init__(policy, token)
        self.tcp_address: tuple[str, int] | None = None
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        self._serving = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        if self.socket_path is not None:
            self._server: socketserver.BaseServer = self._listen_unix(self.socket_path)
        else:
            self._server = self._listen_tcp(tcp_address)

    @property
    def where(self) -> str:
        return describe_address(self.socket_path, self.tcp_address)

    def serve_forever(self) -> None:
        """Answer clients until :meth:`close` (from another thread) or Ctrl-C."""
        self._serving.set()
        try:
            self._server.serve_forever(poll_interval=POLL_INTERVAL_S)
        finally:
            self._serving.clear()

    def start(self) -> PolicyServer:
        """Serve on a background thread and return at once (``with PolicyServer(...).start() as server``)."""
        self._serving.set()  # close() right after start() must still stop the loop the thread is about to run
        self._thread = threading.Thread(target=self.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop listening, hang up on every client, remove the socket file. Calling it twice is harmless."""
        if self._closed:
            return
        self._closed = True
        if self._serving.is_set():
            self._server.shutdown()
        self._server.server_close()
        with self._connections_lock:
            for connection in self._connections:
                _hang_up(connection)
        if self.socket_path is not None:
            self.socket_path.unlink(missing_ok=True)
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ── Listening ───────────────────────────────────────────────────────────────────────────

    def _listen_unix(self, path: Path) -> socketserver.BaseServer:
        prepare_socket_path(path)
        server = _UnixServer(str(path), self._serve_connection, bind_and_activate=False)
        try:
            server.server_bind()
            os.chmod(path, 0o600)  # before listen(): until then nobody can connect, whatever the umask allowed
            server.server_activate()
        except BaseException:
            server.server_close()
            raise
        return server

    def _listen_tcp(self, address: tuple[str, int]) -> socketserver.BaseServer:
        host, port = address
        require_token_beyond_loopback(host, port, self.token)
        try:
            server = _TCPServer((host, port), self._serve_connection)
        except OSError as error:
            raise cannot_listen(host, port, error.strerror or str(error)) from error
        self.tcp_address = server.server_address[:2]
        return server

    # ── Connections ─────────────────────────────────────────────────────────────────────────

    def _serve_connection(self, connection: socket.socket, _address: Any, _server: Any) -> None:
        """One client's requests, answered in order until it hangs up; runs on the connection's own thread.

        ``socketserver`` calls its "request handler class" with these three arguments; any callable does.
        """
        if connection.family != socket.AF_UNIX:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms wait for small replies
        with self._connections_lock:
            self._connections.add(connection)
        try:
            while not self._closed and self._answer_next(connection):  # accepted just as close() ran: hang up
                pass
        finally:
            with self._connections_lock:
                self._connections.discard(connection)

    def _answer_next(self, connection: socket.socket) -> bool:
        """Read one request and answer it; ``False`` once the connection is over."""
        try:
            request = recv_message(connection, sender="client", receiver="server")
        except ProtocolError as error:
            if _send(connection, _error_reply(f"bad message: {error}")):
                _linger(connection)
            return False  # the rest of the stream cannot be trusted to start where a message starts
        except OSError:  # the client hung up (cleanly or not), or close() hung up on it
            return False
        return _send(connection, self.answer(request))


def _error_reply(message: str) -> bytes:
    return encode("error", {"message": message[:MAX_ERROR_CHARS]})


def _send(connection: socket.socket, reply: bytes) -> bool:
    try:
        connection.sendall(reply)
        return True
    except OSError:  # the client left without waiting for its answer
        return False


def _linger(connection: socket.socket) -> None:
    """Half-close, then read and drop what the client still sends, for at most ``LINGER_S``.

    Closing with unread bytes makes the kernel *reset* the connection, and a reset can destroy the
    error reply before the client has read it; draining first lets the refusal arrive.
    """
    deadline = time.monotonic() + LINGER_S
    try:
        connection.shutdown(socket.SHUT_WR)
        connection.settimeout(LINGER_S)
        while time.monotonic() < deadline and connection.recv(64 * 1024):
            pass
    except OSError:  # the client hung up or went quiet: either way, done
        pass


def _hang_up(connection: socket.socket) -> None:
    """Wake the connection's thread (its ``recv`` returns) and tell the client we are gone."""
    try:
        connection.shutdown(socket.SHUT_RDWR)
    except OSError:  # it hung up already
        pass


# ── Where to listen (shared with course_lib.deploy.grpc_transport) ──────────────────────────


def where_to_listen(socket_path: str | Path | None,
                    tcp: str | tuple[str, int] | None) -> tuple[Path | None, tuple[str, int] | None]:
    """The one place a server was told to listen: a socket path, or a TCP ``(host, port)``."""
    if (socket_path is None) == (tcp is None):
        raise ValueError("give the server exactly one place to listen: socket_path=PATH or tcp='HOST:PORT'")
    if socket_path is not None:
        return Path(socket_path), None
    return None, parse_tcp_address(tcp) if isinstance(tcp, str) else tcp


def prepare_socket_path(path: Path) -> None:
    """Make ``path`` ready to bind: short enough for a Unix socket, and free (a dead server's file removed)."""
    if len(os.fsencode(path)) > MAX_SOCKET_PATH_BYTES:
        raise ValueError(f"the socket path {path} is longer than a Unix socket allows "
                         f"({MAX_SOCKET_PATH_BYTES} bytes): choose a shorter one, e.g. /tmp/policy.sock")
    _remove_stale_socket(path)


def require_token_beyond_loopback(host: str, port: int, token: str | None) -> None:
    """Refuse to listen on the network without a token: anyone there could otherwise drive the robot."""
    if not _is_loopback(host) and not token:
        raise ValueError(
            f"listening on {host} puts the policy server on the network, where anyone who reaches port "
            f"{port} could ask it for robot actions: set a shared token (--token or ${TOKEN_ENVIRONMENT}) "
            "that every client must send, or listen on 127.0.0.1 and connect through an SSH tunnel")


def cannot_listen(host: str, port: int, reason: str) -> ValueError:
    return ValueError(f"cannot listen on tcp {host}:{port}: {reason}; is another server using that port? "
                      "Choose another one")


def _remove_stale_socket(path: Path) -> None:
    """Remove the socket file a killed server left behind, but never one a live server still listens on."""
    if not os.path.lexists(path):
        return
    if not stat.S_ISSOCK(path.lstat().st_mode):
        raise ValueError(f"{path} exists and is not a socket; the server will not replace it: choose another path")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:  # nobody listens: left over
        path.unlink(missing_ok=True)
    else:
        raise ValueError(f"another server is already listening on {path}: stop it first, or choose another path")
    finally:
        probe.close()


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False


# ── Command line ────────────────────────────────────────────────────────────────────────────


def build_parser() -> argparse.ArgumentParser:
    parser = cli.parser("Serve a trained policy: observations in, action chunks out (see course_lib.deploy).",
                        prog="python -m course_lib.deploy.server")
    parser.add_argument("--kind", required=True, choices=POLICY_KINDS,
                        help="act: any LeRobot checkpoint (ACT, Diffusion, SmolVLA); vla: a VLA run; dummy: no model")
    parser.add_argument("--policy", help="the checkpoint or run folder (not for dummy)")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--socket", type=Path, help="listen on this Unix socket path (only you may connect)")
    where.add_argument("--tcp", metavar="HOST:PORT", help="listen on TCP, e.g. 127.0.0.1:5555")
    parser.add_argument("--token", default=os.environ.get(TOKEN_ENVIRONMENT),
                        help=f"shared secret every request must carry (default: ${TOKEN_ENVIRONMENT}, which keeps "
                             "it out of the process list); required to listen beyond 127.0.0.1")
    parser.add_argument("--transport", choices=TRANSPORTS, default="course",
                        help="course: the course's own framing (default); grpc: the same messages as gRPC calls")
    parser.add_argument("--delay-s", type=float, default=0.0, help="dummy only: seconds each chunk takes")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    normal_priority()  # started from a thread a video encoder made real-time, its threads would starve the rest
    return serve_until_interrupted(load_chunk_policy(args.kind, args.policy, delay_s=args.delay_s), args)


def serve_until_interrupted(policy: ChunkPolicy, args: argparse.Namespace, note: str = "") -> int:
    """Serve ``policy`` as ``args`` (:func:`build_parser`'s) say until Ctrl-C; ``note`` adds to the banner."""
    server_class = _server_class(args.transport)
    with server_class(policy, socket_path=args.socket, tcp=args.tcp, token=args.token) as server:
        print(f"serving the {server.policy_name} policy (chunks of {policy.chunk_size} actions){note} on {server.where}",
              flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
    return 0


def _server_class(transport: str) -> type[PolicyService]:
    if transport == "grpc":
        from course_lib.deploy.grpc_transport import GrpcPolicyServer  # it builds on this module: imported late

        return GrpcPolicyServer
    return PolicyServer


if __name__ == "__main__":
    sys.exit(cli.run(main))
