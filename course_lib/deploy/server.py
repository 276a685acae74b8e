"""The policy in its own process: observations and an instruction in, a chunk of actions out.

Why a separate process: the model may need a GPU machine while the robot's control loop runs next to
the arm, and a crash or a slow step of the model must not take the control loop with it. The server
answers three requests (:mod:`course_lib.deploy.protocol` carries them):

=============  ===============================================================================================
``health``     ``status`` ok, ``protocol`` version, ``policy`` name, ``chunk_size``, ``uptime_s``, ``waiting``
``features``   the observation the policy needs: name -> dtype and shape
``infer``      ``instruction`` plus the observation's arrays -> ``chunk`` (chunk_size, 6), ``compute_ms``
=============  ===============================================================================================

Anything wrong (an unknown request, a camera at the wrong size, NaN in the joint state, a policy that
raises or returns NaN) is answered with an ``error`` message that says what and how to fix it; the
server keeps serving. A message that breaks the protocol gets an error too, and then its connection is
closed, since the stream is out of step. The log gets one line per kind of problem at most every
``LOG_INTERVAL_S`` (how many more there were, in the next), and a traceback only for a policy that raised.

Under load, nothing grows without bound. Each connection has its own thread, so a slow or broken client
never holds up the others, but at most ``MAX_CONNECTIONS`` of them: one more is told "busy" and hung
up on. A new connection must send its first request within ``FIRST_REQUEST_TIMEOUT_S``, a quiet one is
closed after ``IDLE_TIMEOUT_S`` (the client reconnects by itself), and a message that has begun must
arrive whole within ``MESSAGE_TIMEOUT_S``. The model answers one request at a time and at most
``MAX_WAITING`` more wait for it; a request beyond those, or one whose wait would outlast the timeout
its client sent, is answered at once with an ``error`` whose ``code`` is ``busy`` (the client raises
:class:`~course_lib.deploy.client.ServerBusy`: retry in a moment). A request whose client stopped
waiting is dropped before the model sees it, so a burst never leaves a backlog behind.

Where it listens: a Unix socket (only its owner may connect: mode 0o600; and the client checks that the
process listening runs as its own user), or TCP with a shared token of at least ``MIN_TOKEN_CHARS``
characters that every request must carry, checked before the request's payload is read. The token is
needed on 127.0.0.1 too: a port, unlike a socket file, has no owner, so without one every user and
program of the machine could ask for robot actions. The token proves who asks, it does not encrypt:
across an untrusted network, use an SSH tunnel or a VPN.

    python -m course_lib.deploy.server --kind act --policy outputs/act/checkpoints/last/pretrained_model \\
        --socket "$XDG_RUNTIME_DIR/policy.sock"

``--transport grpc`` carries the same messages as the bodies of gRPC calls instead
(:mod:`course_lib.deploy.grpc_transport`); what is answered, and how, is :class:`PolicyService`'s either way.
SIGTERM stops either as Ctrl-C does: clients are hung up on and the socket file is removed.
"""

from __future__ import annotations

import argparse
import hmac
import ipaddress
import logging
import math
import os
import select
import signal
import socket
import socketserver
import stat
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from course_lib import cli
from course_lib.deploy.policies import (
    N_JOINTS, POLICY_KINDS, ChunkPolicy, load_chunk_policy, observation_problem, observation_value_problem,
)
from course_lib.deploy.protocol import (
    BUSY, PROTOCOL_VERSION, Message, ProtocolError, decode, describe_address, encode, parse_tcp_address, recv_message,
)
from course_lib.scheduling import normal_priority

MAX_SOCKET_PATH_BYTES = 107  # sockaddr_un holds 108 bytes, the last one a NUL
MAX_ERROR_CHARS = 2000  # an error reply stays far below the protocol's header limit
POLL_INTERVAL_S = 0.1  # how soon close() stops the accept loop
LINGER_S = 0.5  # after refusing a broken message: how long to wait for the client to read the refusal
TOKEN_ENVIRONMENT = "POLICY_SERVER_TOKEN"
MIN_TOKEN_CHARS = 16
"""A shorter token can be guessed; ``secrets.token_urlsafe(24)`` makes one of 32 characters."""
MAKE_TOKEN = 'python -c "import secrets; print(secrets.token_urlsafe(24))"'
PRIVATE_SOCKET_EXAMPLE = "$XDG_RUNTIME_DIR/policy.sock"
"""A socket path in a folder only its user may write: nobody else can take the name first."""
TRANSPORTS = ("course", "grpc")

LISTEN_BACKLOG = 128
"""New connections the kernel queues for the accept loop (socketserver's default of 5 refused a burst at once)."""
MAX_CONNECTIONS = 64
"""Clients connected at once, one thread each (500 idle connections once made 507 threads)."""
MAX_WAITING = 4
"""Requests that may wait for the model while it computes another; one more is told "busy" at once."""
ANSWER_BY_FRACTION = 0.8
"""A request is told "busy" rather than wait past this share of its client's timeout, so the answer still arrives."""
COMPUTE_SMOOTHING = 0.2
"""Weight of the latest compute time in the running estimate that says how long the model takes."""
FIRST_REQUEST_TIMEOUT_S = 10.0
"""A new connection that sends no whole request within this is closed: it holds a thread and says nothing."""
IDLE_TIMEOUT_S = 60.0
"""A connection quiet for this long is closed (a client reconnects by itself at its next request)."""
MESSAGE_TIMEOUT_S = 30.0
"""A message, once begun, must arrive whole within this (32 MiB at 10 Mbit/s takes 27 s)."""
LOG_INTERVAL_S = 10.0
"""One log line per kind of problem at most this often: 4,000 bad messages once wrote 418 KB of tracebacks."""

Reply = tuple[str, dict[str, Any], dict[str, np.ndarray]]

logger = logging.getLogger(__name__)


class BadRequest(ValueError):
    """The client asked for something wrong (its fault, not the policy's): answered; ``kind`` groups it in the log."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind


class Busy(Exception):
    """No room for the request now: the model's queue is full, or the wait would outlast the client's timeout."""


class PolicyFailure(RuntimeError):
    """The policy answered, but with actions no robot may receive (NaN, a wrong shape)."""


class _Abandoned(Exception):
    """The client stopped waiting before the model's turn came: nobody would read the answer."""


@dataclass
class Call:
    """One request as its transport received it: when, and how to tell whether its client still waits."""

    received: float
    """``time.monotonic()`` when the request had arrived."""
    client_gone: Callable[[], bool]


def _never() -> bool:
    return False


class _UnixServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True  # a client that never hangs up must not keep the server from exiting
    request_queue_size = LISTEN_BACKLOG


class _TCPServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True  # a restarted server can listen again at once on the same port
    request_queue_size = LISTEN_BACKLOG


class _TCP6Server(_TCPServer):
    address_family = socket.AF_INET6


class _LogLimiter:
    """Lets one log line per kind of event through every ``LOG_INTERVAL_S``, and counts the ones it held back."""

    def __init__(self):
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._held_back: Counter[str] = Counter()

    def allow(self, kind: str) -> int | None:
        """Lines of ``kind`` held back since the last one, if a line may be logged now; ``None`` if not."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -math.inf) < LOG_INTERVAL_S:
                self._held_back[kind] += 1
                return None
            self._last[kind] = now
            return self._held_back.pop(kind, 0)


class _ModelLine:
    """The model's turns, first come first served: one request computes, at most ``MAX_WAITING`` wait in line.

    First come first served, unlike a lock (whose waiters win in any order), so that a request waits only for
    those that came before it: its wait is bounded by the line's length, and "busy" is said early and honestly.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._line: deque[threading.Event] = deque()
        self._computing = False
        self.compute_s = 0.0
        """A running estimate of the model's time per request, from those it answered so far."""

    @property
    def waiting(self) -> int:
        """Requests in line for the model now (the one it computes not counted)."""
        return len(self._line)

    def record(self, compute_s: float) -> None:
        """Fold one request's compute time into :attr:`compute_s`."""
        self.compute_s += COMPUTE_SMOOTHING * (compute_s - self.compute_s)

    @contextmanager
    def turn(self, wait_s: float | None) -> Iterator[None]:
        """Hold the model; :class:`Busy` if the line is full or the turn would not come within ``wait_s`` (``None``:
        as long as it takes)."""
        if not self._enter(wait_s):
            raise Busy("the model would not answer within the client's timeout: retry in a moment, or give the "
                       "client a longer timeout_s")
        try:
            yield
        finally:
            self._leave()

    def _enter(self, wait_s: float | None) -> bool:
        with self._lock:
            if not self._computing:
                self._computing = True
                return True
            if len(self._line) >= MAX_WAITING:
                raise Busy(f"{MAX_WAITING} requests already wait for the model: retry in a moment; if it stays "
                           "busy, let fewer clients share this server, or give each its own")
            if wait_s is not None and (len(self._line) + 1) * self.compute_s > wait_s:
                return False  # the turns ahead would take longer than the client waits: say so now, not later
            turn = threading.Event()
            self._line.append(turn)
        if turn.wait(wait_s):
            return True
        with self._lock:
            if turn.is_set():  # handed the model just as the wait ran out
                return True
            self._line.remove(turn)
            return False

    def _leave(self) -> None:
        with self._lock:
            if self._line:
                self._line.popleft().set()  # straight to the next in line: nobody can jump the queue
            else:
                self._computing = False


class PolicyService:
    """What a policy server answers, whatever carries the requests: :class:`PolicyServer` (its own sockets) and
    :class:`~course_lib.deploy.grpc_transport.GrpcPolicyServer` (gRPC) check and refuse the very same things.
    """

    def __init__(self, policy: ChunkPolicy, token: str | None = None):
        self.policy, self.token = policy, check_token(token)
        self.started = time.monotonic()
        self._handlers = {"health": self._health, "features": self._features, "infer": self._infer}
        self._model = _ModelLine()
        self._log_limiter = _LogLimiter()

    @property
    def policy_name(self) -> str:
        """``act``, ``smolvla``, ``vla``, ``dummy``…: a served policy need not have a ``name``, any object will do."""
        return getattr(self.policy, "name", type(self.policy).__name__)

    def answer_encoded(self, data: bytes, client_gone: Callable[[], bool] = _never) -> bytes:
        """The reply to one whole encoded request (a gRPC body); a broken one is refused, and the next read as usual."""
        try:
            request = decode(data, sender="client", receiver="server")
        except ProtocolError as error:
            self._note("bad message", f"refused a broken message: {error}")
            return _error_reply(f"bad message: {error}")
        return self.answer(request, client_gone) or _error_reply("the client stopped waiting for this answer")

    def answer(self, request: Message, client_gone: Callable[[], bool] = _never) -> bytes | None:
        """The encoded reply to one request; every failure becomes an ``error`` reply that names it.

        ``client_gone`` says whether the client has hung up: if it had before the model's turn came, the
        request is dropped and there is no reply (``None``).
        """
        try:
            return encode(*self._dispatch(request, Call(time.monotonic(), client_gone)))
        except BadRequest as error:
            self._note(error.kind, f"refused a {request.kind!r} request: {error}")
            return _error_reply(str(error))
        except Busy as error:
            self._note(BUSY, f"told a client busy: {error}")
            return _busy_reply(str(error))
        except _Abandoned:
            self._note("abandoned", "dropped a request: its client had stopped waiting before the model's turn came")
            return None
        except PolicyFailure as error:
            self._note(f"{request.kind} failure", f"a {request.kind!r} request failed: {error}")
            return _error_reply(f"{request.kind} failed: {error}")
        except Exception as error:  # a bug in the policy (or here): reported, logged, and the server goes on
            self._note(f"{request.kind} {type(error).__name__}", f"a {request.kind!r} request failed", exc_info=True)
            return _error_reply(f"{request.kind} failed: {type(error).__name__}: {error}")

    def _note(self, kind: str, message: str, exc_info: bool = False) -> None:
        """Log ``message`` unless a line of the same ``kind`` went out less than ``LOG_INTERVAL_S`` ago."""
        held_back = self._log_limiter.allow(kind)
        if held_back is not None:
            more = f" (and {held_back} more like it since the last such line)" if held_back else ""
            logger.log(logging.ERROR if exc_info else logging.WARNING, "%s%s", message, more, exc_info=exc_info)

    def authenticate(self, header: dict[str, Any]) -> None:
        """Refuse a request without the server's token (a no-op without one); given the header, before the payload."""
        if self.token is None:
            return
        given = header.get("token")
        if not isinstance(given, str):
            raise BadRequest("this server requires a token: pass the shared token (PolicyClient(token=...))", "token")
        if not hmac.compare_digest(given.encode(), self.token.encode()):  # same time for every wrong guess
            raise BadRequest("wrong token: use the token the server was started with", "token")

    def _dispatch(self, request: Message, call: Call) -> Reply:
        self.authenticate(request.fields)
        handler = self._handlers.get(request.kind)
        if handler is None:
            raise BadRequest(f"unknown request type {request.kind!r}; requests: {', '.join(self._handlers)}",
                             "unknown request")
        return handler(request, call)

    # ── Requests ────────────────────────────────────────────────────────────────────────────

    def _health(self, request: Message, _call: Call) -> Reply:
        return "health", {"status": "ok", "protocol": PROTOCOL_VERSION,
                          "policy": self.policy_name,
                          "chunk_size": self.policy.chunk_size,
                          "uptime_s": time.monotonic() - self.started,
                          "waiting": self._model.waiting}, {}

    def _features(self, request: Message, _call: Call) -> Reply:
        return "features", {"features": self.policy.features}, {}

    def _infer(self, request: Message, call: Call) -> Reply:
        instruction = request.fields.get("instruction")
        if not isinstance(instruction, str):
            raise BadRequest("an infer request needs an 'instruction' string, e.g. "
                             "'pick the red cube and place it in the bin'", "instruction")
        problem = observation_problem(request.arrays, self.policy.features)
        if problem:
            raise BadRequest(problem, "observation features")
        problem = observation_value_problem(request.arrays)
        if problem:
            raise BadRequest(problem, "observation values")
        timeout_s = _client_timeout_s(request.fields)
        with self._model.turn(self._longest_wait_s(call, timeout_s)):
            if call.client_gone() or (timeout_s is not None and time.monotonic() > call.received + timeout_s):
                raise _Abandoned
            start = time.perf_counter()
            chunk = self.policy.predict_chunk(request.arrays, instruction)
            compute_s = time.perf_counter() - start
            self._model.record(compute_s)
        return "infer", {"compute_ms": compute_s * 1000}, {"chunk": self._checked_chunk(chunk)}

    def _longest_wait_s(self, call: Call, timeout_s: float | None) -> float | None:
        """How long a request may wait for the model: as long as it takes (``None``) if its client sent no timeout,
        else until its answer would leave later than ``ANSWER_BY_FRACTION`` of it (0: only if the model is free)."""
        if timeout_s is None:
            return None
        return max(0.0, call.received + ANSWER_BY_FRACTION * timeout_s - self._model.compute_s - time.monotonic())

    def _checked_chunk(self, chunk: np.ndarray) -> np.ndarray:
        """The policy's chunk as float32, or an error: a robot must never receive NaN as a joint target."""
        chunk = np.asarray(chunk, dtype=np.float32)
        expected = (self.policy.chunk_size, N_JOINTS)
        if chunk.shape != expected:
            raise PolicyFailure(f"the policy returned actions of shape {chunk.shape}, expected {expected}")
        non_finite = int(np.sum(~np.isfinite(chunk)))
        if non_finite:
            raise PolicyFailure(f"the policy produced {non_finite} non-finite actions (NaN or inf); "
                                "none were sent to the robot")
        return chunk


def _client_timeout_s(fields: dict[str, Any]) -> float | None:
    """The ``timeout_s`` the client sent (how long it waits for this answer), or ``None`` if it sent none."""
    timeout_s = fields.get("timeout_s")
    if timeout_s is None:
        return None
    if type(timeout_s) not in (int, float) or not math.isfinite(timeout_s) or timeout_s <= 0:
        raise BadRequest(f"'timeout_s' must be a positive number of seconds, got {timeout_s!r}", "timeout_s")
    return float(timeout_s)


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
        self._server.verify_request = self._admit  # asked by the accept loop, before it starts a connection's thread

    @property
    def where(self) -> str:
        return describe_address(self.socket_path, self.tcp_address)

    def serve_forever(self) -> None:
        """Answer clients until :meth:`close` (from another thread), Ctrl-C or SIGTERM."""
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
            try:
                server.server_bind()
            except OSError as error:
                raise ValueError(f"cannot listen on unix socket {path}: {error.strerror or error}; may you write to "
                                 f"{path.parent}? Choose another path, e.g. {PRIVATE_SOCKET_EXAMPLE}") from error
            os.chmod(path, 0o600)  # before listen(): until then nobody can connect, whatever the umask allowed
            server.server_activate()
        except BaseException:
            server.server_close()
            raise
        return server

    def _listen_tcp(self, address: tuple[str, int]) -> socketserver.BaseServer:
        host, port = address
        require_token_on_tcp(host, port, self.token)
        server_class = _TCP6Server if ":" in host else _TCPServer
        try:
            server = server_class((host, port), self._serve_connection)
        except OSError as error:
            raise cannot_listen(host, port, error.strerror or str(error)) from error
        self.tcp_address = server.server_address[:2]
        return server

    # ── Connections ─────────────────────────────────────────────────────────────────────────

    def _admit(self, connection: socket.socket, _address: Any) -> bool:
        """Whether a new connection gets a thread: no once ``MAX_CONNECTIONS`` are open (it is told "busy")."""
        with self._connections_lock:
            if len(self._connections) < MAX_CONNECTIONS:
                self._connections.add(connection)
                return True
        message = (f"{MAX_CONNECTIONS} clients are connected already: retry in a moment, or stop the clients you "
                   "do not need")
        self._note(BUSY, f"refused a connection: {message}")
        try:
            connection.setblocking(False)  # the accept loop must never wait for one client
            connection.send(_busy_reply(message))
        except OSError:  # its buffer is full or it left: it learns from the hang-up alone
            pass
        return False

    def _serve_connection(self, connection: socket.socket, _address: Any, _server: Any) -> None:
        """One client's requests, answered in order until it hangs up or goes quiet; runs on its own thread.

        ``socketserver`` calls its "request handler class" with these three arguments; any callable does.
        """
        if connection.family != socket.AF_UNIX:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms wait for small replies
        try:
            connection.settimeout(FIRST_REQUEST_TIMEOUT_S)
            while not self._closed and self._answer_next(connection):  # accepted just as close() ran: hang up
                connection.settimeout(IDLE_TIMEOUT_S)
        finally:
            with self._connections_lock:
                self._connections.discard(connection)

    def _answer_next(self, connection: socket.socket) -> bool:
        """Read one request and answer it; ``False`` once the connection is over."""
        try:
            request = recv_message(connection, sender="client", receiver="server", check_header=self.authenticate,
                                   message_timeout_s=MESSAGE_TIMEOUT_S)
        except (ProtocolError, BadRequest) as error:  # BadRequest: no token or a wrong one, before the payload
            kind, message = ("bad message", f"bad message: {error}") if isinstance(error, ProtocolError) \
                else (error.kind, str(error))
            self._note(kind, f"refused a message and hung up: {message}")
            if _send(connection, _error_reply(message)):
                _linger(connection)
            return False  # the rest of the stream cannot be trusted to start where a message starts
        except OSError:  # the client hung up (cleanly or not), went quiet, or close() hung up on it
            return False
        reply = self.answer(request, lambda: _client_gone(connection))
        return reply is not None and _send(connection, reply)


def _error_reply(message: str) -> bytes:
    return encode("error", {"message": message[:MAX_ERROR_CHARS]})


def _busy_reply(message: str) -> bytes:
    return encode("error", {"message": message[:MAX_ERROR_CHARS], "code": BUSY})


def _send(connection: socket.socket, reply: bytes) -> bool:
    try:
        connection.sendall(reply)
        return True
    except OSError:  # the client left without waiting for its answer
        return False


def _client_gone(connection: socket.socket) -> bool:
    """Whether the client hung up (say, its timeout ran out) while its request waited; never blocks."""
    poller = select.poll()
    poller.register(connection, select.POLLIN)
    if not poller.poll(0):  # nothing to read: it still waits
        return False
    try:
        return connection.recv(1, socket.MSG_PEEK) == b""  # readable and empty: it closed its end
    except OSError:  # reset
        return True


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


def check_token(token: str | None) -> str | None:
    """``token``, or ``None`` for none (an empty one too); one too short to resist guessing is refused."""
    if not token:
        return None
    if len(token.strip()) < MIN_TOKEN_CHARS:
        raise ValueError(f"the token has {len(token.strip())} characters (spaces aside), too few to resist "
                         f"guessing: use at least {MIN_TOKEN_CHARS}, random ones. Make one with {MAKE_TOKEN} and "
                         f"give it to both sides in ${TOKEN_ENVIRONMENT}")
    return token


def prepare_socket_path(path: Path) -> None:
    """Make ``path`` ready to bind: short enough for a Unix socket, in a folder that exists, and free."""
    if len(os.fsencode(path)) > MAX_SOCKET_PATH_BYTES:
        raise ValueError(f"the socket path {path} is longer than a Unix socket allows "
                         f"({MAX_SOCKET_PATH_BYTES} bytes): choose a shorter one, e.g. {PRIVATE_SOCKET_EXAMPLE}")
    if not path.parent.is_dir():
        raise ValueError(f"cannot listen on unix socket {path}: its folder {path.parent} does not exist (No such "
                         f"file or directory): create it (mkdir -p -m 700 {path.parent}) or choose another path")
    _remove_stale_socket(path)


def require_token_on_tcp(host: str, port: int, token: str | None) -> None:
    """Refuse TCP without a token: a port has no owner, so anyone who reaches it could drive the robot."""
    if token:
        return
    make = (f"set a shared token (${TOKEN_ENVIRONMENT}, or --token) that every client must send; make one with "
            f"{MAKE_TOKEN}")
    if _is_loopback(host):
        raise ValueError(f"listening on {describe_address(None, (host, port))} without a token would answer every "
                         "user and program of this machine (a port, unlike a Unix socket, has no owner): "
                         f"{make}; or listen on a Unix socket (--socket), which only you can reach")
    raise ValueError(
        f"listening on {host} puts the policy server on the network, where anyone who reaches port {port} could "
        f"ask it for robot actions: {make}; or listen on 127.0.0.1, with a token too, and connect through an SSH "
        "tunnel")


def cannot_listen(host: str, port: int, reason: str) -> ValueError:
    return ValueError(f"cannot listen on {describe_address(None, (host, port))}: {reason}; is another server using "
                      "that port? Choose another one")


def _remove_stale_socket(path: Path) -> None:
    """Remove the socket file a killed server left behind, but never one a live server still listens on."""
    if not os.path.lexists(path):
        return
    status = path.lstat()
    if not stat.S_ISSOCK(status.st_mode):
        raise ValueError(f"{path} exists and is not a socket; the server will not replace it: choose another path")
    if status.st_uid != os.getuid():
        raise ValueError(f"{path} is the socket of another user (uid {status.st_uid}), who may be listening there in "
                         "your server's place (course clients refuse a server of another user): choose a socket in "
                         f"a folder only you can write, e.g. {PRIVATE_SOCKET_EXAMPLE}")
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
    where.add_argument("--socket", type=Path,
                       help="listen on this Unix socket path (only you may connect); put it in a folder only you can "
                            f"write, e.g. {PRIVATE_SOCKET_EXAMPLE}, so that nobody can take the name first")
    where.add_argument("--tcp", metavar="HOST:PORT", help="listen on TCP, e.g. 127.0.0.1:5555 or [::1]:5555 "
                                                          "(needs a token)")
    parser.add_argument("--token", default=os.environ.get(TOKEN_ENVIRONMENT),
                        help=f"shared secret every request must carry, at least {MIN_TOKEN_CHARS} characters "
                             f"(default: ${TOKEN_ENVIRONMENT}, which keeps it out of the process list); required on "
                             "TCP")
    parser.add_argument("--transport", choices=TRANSPORTS, default="course",
                        help="course: the course's own framing (default); grpc: the same messages as gRPC calls")
    parser.add_argument("--delay-s", type=float, default=0.0, help="dummy only: seconds each chunk takes")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    normal_priority()  # started from a thread a video encoder made real-time, its threads would starve the rest
    return serve_until_interrupted(load_chunk_policy(args.kind, args.policy, delay_s=args.delay_s), args)


def serve_until_interrupted(policy: ChunkPolicy, args: argparse.Namespace, note: str = "") -> int:
    """Serve ``policy`` as ``args`` (:func:`build_parser`'s) say until Ctrl-C or SIGTERM; ``note`` joins the banner."""
    server_class = _server_class(args.transport)
    with server_class(policy, socket_path=args.socket, tcp=args.tcp, token=args.token) as server:
        previous = signal.signal(signal.SIGTERM, _interrupt)  # kill, systemd, docker stop: clean up as for Ctrl-C
        try:
            print(f"serving the {server.policy_name} policy (chunks of {policy.chunk_size} actions){note} on "
                  f"{server.where}", flush=True)
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _interrupt(_signal_number: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def _server_class(transport: str) -> type[PolicyService]:
    if transport == "grpc":
        from course_lib.deploy.grpc_transport import GrpcPolicyServer  # it builds on this module: imported late

        return GrpcPolicyServer
    return PolicyServer


if __name__ == "__main__":
    sys.exit(cli.run(main))
