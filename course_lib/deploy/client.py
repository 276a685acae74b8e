"""The robot's side of the policy server: send an observation and an instruction, get a chunk of actions.

Two kinds of failure, kept apart because a control loop reacts differently to each:

* :class:`ServerError`: the server answered, and the answer is "no" (a camera at the wrong size, a wrong
  token, a policy that crashed). Retrying the same request will not help; the message says what will.
* :class:`ServerUnavailable`: no answer at all (not running, crashed, too slow for ``timeout_s``). The
  robot should hold still; the next call connects afresh, so the client survives a server restart.
  Its subclass :class:`ServerBusy` is the server's own "busy, retry": it is up but has more requests
  than it can answer within ``timeout_s`` (which every request tells it).

Over a Unix socket the client first checks who listens: a process of another user (who took the path
before your server did) is refused with :class:`UntrustedServer`, never asked for actions. Pass
``server_uid`` to trust another user's server on purpose.

    with PolicyClient(socket_path="/tmp/policy.sock") as client:
        client.check_features(features_of(observation))
        result = client.infer(observation, "pick the red cube and place it in the bin")
        result.chunk, result.compute_ms, result.transport_ms

:class:`~course_lib.deploy.grpc_transport.GrpcPolicyClient` asks the same over gRPC; both share
:class:`PolicyClientBase`, so they raise the same errors for the same failures.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np

from course_lib.deploy.policies import Features, describe_features, feature_differences
from course_lib.deploy.protocol import (
    BUSY, ConnectionClosed, Message, ProtocolError, describe_address, encode, parse_tcp_address, recv_message,
)

CONNECT_RETRY_S = 0.01
"""How soon to knock again while a Unix socket's queue of new connections is full (within ``timeout_s``)."""
HANG_UPS = (ConnectionClosed, BrokenPipeError, ConnectionResetError)
"""What a connection the server has closed gives the next request: on a reused one, the cue to reconnect."""


class ServerError(RuntimeError):
    """The server refused the request; the message is the server's own explanation."""


class ServerUnavailable(ConnectionError):
    """No answer from the server: it is not running, crashed, or did not answer within the timeout."""


class ServerBusy(ServerUnavailable):
    """The server is up but has more requests than it can answer in time: hold still and retry in a moment."""


class UntrustedServer(ServerError):
    """The process at the socket runs as another user than the server the client trusts: it is not asked at all."""


@dataclass
class InferResult:
    """One predicted chunk and where the time went."""

    chunk: np.ndarray
    """``(chunk_size, 6)`` float32 actions in joint units (LeRobot degrees; gripper 0-100)."""
    compute_ms: float
    """Time inside the policy's ``predict_chunk``, measured by the server."""
    round_trip_ms: float
    """From encoding the request to the decoded reply, measured here: compute plus transport."""

    @property
    def transport_ms(self) -> float:
        """What the separate process costs: encoding, the socket both ways, decoding, waiting for the model."""
        return self.round_trip_ms - self.compute_ms


class PolicyClientBase(ABC):
    """The requests a policy client makes and what their answers mean, whatever carries them.

    A transport adds three methods: :meth:`_connect` (before the clock of a round trip starts),
    :meth:`_exchange` (one encoded request out, the decoded reply back) and :meth:`close`.
    """

    start_command = "python -m course_lib.deploy.server"
    """How to start the server this client talks to, for the error that finds none."""

    def __init__(self, socket_path: str | Path | None = None, tcp: str | tuple[str, int] | None = None,
                 token: str | None = None, timeout_s: float = 1.0, server_uid: int | None = None):
        if (socket_path is None) == (tcp is None):
            raise ValueError("tell the client where the server listens: socket_path=PATH or tcp='HOST:PORT'")
        self.socket_path = Path(socket_path) if socket_path is not None else None
        self.tcp_address = parse_tcp_address(tcp) if isinstance(tcp, str) else tcp
        self.token, self.timeout_s = token, timeout_s
        self.server_uid = os.getuid() if server_uid is None else server_uid
        """The user a server on a Unix socket must run as (default: yours)."""

    @property
    def where(self) -> str:
        return describe_address(self.socket_path, self.tcp_address)

    def health(self) -> dict[str, Any]:
        """``status``, ``protocol``, ``policy``, ``chunk_size``, ``uptime_s``, ``waiting`` (requests in line for the model)."""
        return self._request("health")[0].fields

    def features(self) -> Features:
        """The observation the server's policy needs: name -> ``{"dtype", "shape"}``."""
        return self._request("features")[0].fields["features"]

    def infer(self, observation: dict[str, np.ndarray], instruction: str) -> InferResult:
        """The policy's chunk for one observation (e.g. ``{"state": (6,) float32, "front": (H, W, 3) uint8}``)."""
        reply, round_trip_ms = self._request("infer", {"instruction": instruction}, observation)
        return InferResult(reply.arrays["chunk"], reply.fields["compute_ms"], round_trip_ms)

    def check_features(self, provided: Features) -> Features:
        """The server's features, or a ``ValueError`` listing every way ``provided`` differs from them.

        Call it once before the control loop starts, with ``features_of(first_observation)``
        (:func:`course_lib.deploy.policies.features_of`): a mismatch then stops the program at once,
        not at the first step of the arm.
        """
        expected = self.features()
        problems = feature_differences(provided, expected)
        if problems:
            raise ValueError(f"the robot's observation does not fit the policy served at {self.where}: "
                             f"{'; '.join(problems)} (the policy expects {describe_features(expected)})")
        return expected

    @abstractmethod
    def close(self) -> None:
        """Hang up; the next request connects again."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _request(self, kind: str, fields: dict[str, Any] | None = None,
                 arrays: dict[str, np.ndarray] | None = None) -> tuple[Message, float]:
        """The server's reply and the round trip in milliseconds; an ``error`` reply raises :class:`ServerError`."""
        self._connect()
        start = time.perf_counter()
        reply = self._exchange(encode(kind, {**(fields or {}), "timeout_s": self.timeout_s, **self._token_field()},
                                      arrays))
        round_trip_ms = (time.perf_counter() - start) * 1000
        if reply.kind == "error":
            message = reply.fields.get("message", "the server reported an error without a message")
            if reply.fields.get("code") == BUSY:
                raise ServerBusy(f"the policy server at {self.where} is busy: {message}")
            raise ServerError(message)
        return reply, round_trip_ms

    @abstractmethod
    def _connect(self) -> None:
        """Be ready to send (or raise :class:`ServerUnavailable`)."""

    @abstractmethod
    def _exchange(self, request: bytes) -> Message:
        """Send one encoded request and return the decoded reply (or raise :class:`ServerUnavailable`)."""

    def _token_field(self) -> dict[str, str]:
        return {"token": self.token} if self.token else {}

    def _check_owner(self, uid: int) -> None:
        """Refuse a server on a Unix socket that runs as another user: whoever took the path first."""
        if uid != self.server_uid:
            raise UntrustedServer(
                f"the process listening on {self.where} runs as uid {uid}, not uid {self.server_uid}: it is not "
                "your policy server, and its actions could be anyone's. Stop it, or start your server on a socket "
                "in a folder only you can write (e.g. $XDG_RUNTIME_DIR/policy.sock); to trust that user's server, "
                f"pass server_uid={uid}")

    def _unreachable(self, reason: str) -> ServerUnavailable:
        return ServerUnavailable(f"cannot reach the policy server at {self.where} ({reason}): "
                                 f"is it running? Start it with {self.start_command}")

    def _too_slow(self) -> ServerUnavailable:
        return ServerUnavailable(f"the policy server at {self.where} did not answer within {self.timeout_s} s: "
                                 "is it overloaded, or does this model need a longer timeout_s?")


class PolicyClient(PolicyClientBase):
    """Talks to one :class:`~course_lib.deploy.server.PolicyServer`; connects on the first request.

    ``timeout_s`` bounds connecting and each wait for the server's bytes: give a slow model (a VLA on
    a CPU) more. A connection the server closed while it was quiet (its idle timeout) is replaced at the
    next request, unseen. Not thread-safe: one client per control loop.
    """

    def __init__(self, socket_path: str | Path | None = None, tcp: str | tuple[str, int] | None = None,
                 token: str | None = None, timeout_s: float = 1.0, server_uid: int | None = None):
        super().__init__(socket_path, tcp, token, timeout_s, server_uid)
        self._connection: socket.socket | None = None
        self._answered = False  # whether the connection has carried a reply (then the server may have closed it since)

    def close(self) -> None:
        """Hang up; the next request connects again."""
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def _connect(self) -> None:
        if self._connection is not None:
            return
        try:
            self._connection = self._open()
        except ServerUnavailable:
            raise
        except OSError as error:
            raise self._unavailable(error) from error
        self._answered = False

    def _exchange(self, request: bytes) -> Message:
        while True:
            reused = self._answered
            try:
                return self._send_and_receive(request)
            except HANG_UPS as error:
                self.close()
                if not reused:
                    raise self._unavailable(error) from error
            self._connect()  # the server closed the quiet connection (its idle timeout, a restart): once more, anew

    def _send_and_receive(self, request: bytes) -> Message:
        """One request out, its reply back; hang-ups are left to :meth:`_exchange`, other failures close it."""
        try:
            try:
                self._connection.sendall(request)
            except (BrokenPipeError, ConnectionResetError):
                pass  # it hung up, perhaps after saying why (a server with no room says "busy"): read that first
            reply = recv_message(self._connection, sender="server", receiver="client")
        except HANG_UPS:
            raise
        except OSError as error:  # a timeout, a server that cannot be reached
            self.close()
            raise self._unavailable(error) from error
        except ProtocolError:  # a reply we cannot read (another protocol version?): the stream is out of step
            self.close()
            raise
        self._answered = True
        return reply

    def _open(self) -> socket.socket:
        if self.socket_path is None:
            connection = socket.create_connection(self.tcp_address, timeout=self.timeout_s)
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms wait for small requests
            return connection
        deadline = time.monotonic() + self.timeout_s
        while True:
            connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            connection.settimeout(self.timeout_s)
            try:
                connection.connect(str(self.socket_path))
                self._check_owner(_peer_uid(connection, self.socket_path))
                return connection
            except BlockingIOError:  # its queue of new connections is full: busy, not gone (a timeout makes it say so)
                connection.close()
                if time.monotonic() >= deadline:
                    raise ServerBusy(f"the policy server at {self.where} is busy: it accepted no new connection within "
                                     f"{self.timeout_s} s; retry in a moment, or let fewer clients share it") from None
                time.sleep(CONNECT_RETRY_S)
            except BaseException:
                connection.close()
                raise

    def _unavailable(self, error: OSError) -> ServerUnavailable:
        return self._too_slow() if isinstance(error, TimeoutError) else self._unreachable(error.strerror or str(error))


def _peer_uid(connection: socket.socket, path: Path) -> int:
    """The user the process at the other end of a Unix socket runs as.

    From the kernel where it says (``SO_PEERCRED``, Linux): the listening process itself, whatever the
    file. Elsewhere the socket file's owner, i.e. whoever bound it.
    """
    if hasattr(socket, "SO_PEERCRED"):
        credentials = struct.Struct("3i")  # pid, uid, gid
        _pid, uid, _gid = credentials.unpack(connection.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                                     credentials.size))
        return uid
    return path.stat().st_uid
