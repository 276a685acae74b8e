"""The policy server over gRPC: the course's own messages as the bodies of one standard RPC.

Why gRPC: it is the maintained, standard way for two processes to call each other, with clients in every
language. It runs over HTTP/2, which frames each message itself (a broken request cannot push the
stream out of step, so the connection stays usable after one), carries many calls on one connection,
and gives every call a *deadline* and a status code (``UNAVAILABLE``, ``DEADLINE_EXCEEDED``…) that
says what went wrong. LeRobot's own asynchronous inference (``lerobot.async_inference``) uses it too.

Why the bodies are still :mod:`course_lib.deploy.protocol`'s messages: gRPC frames the bytes, it does
not make them safe to read. LeRobot's async inference puts *pickles* in its protobuf ``bytes`` fields
(a ``TimedObservation`` one way, the action chunk the other), and unpickling runs whatever code the
bytes ask for: anyone who reaches the port could take over the process that drives the robot. Here the
body of a call is exactly what :func:`~course_lib.deploy.protocol.encode` writes (a JSON header, then
the arrays as raw bytes with their dtype and shape), read back by
:func:`~course_lib.deploy.protocol.decode` with every check of the course's own transport. So there is
no ``.proto`` file and no generated code: one method, ``so100.PolicyServer/Call``, takes and returns
raw bytes, and the course's protocol (versioned in its header) is the schema.

Everything else is the course's server, shared rather than copied: :class:`GrpcPolicyServer` answers
with :class:`~course_lib.deploy.service.PolicyService` (the same token, feature and NaN checks, the same
``error`` replies, the same "busy" when the model's queue is full), listens where
:class:`~course_lib.deploy.server.PolicyServer` would, under the same rules
(:mod:`course_lib.deploy.listening`: an owner-only Unix socket, or TCP with a token), and
:class:`GrpcPolicyClient` raises the same :class:`~course_lib.deploy.client.ServerError`,
:class:`~course_lib.deploy.client.ServerUnavailable` and :class:`~course_lib.deploy.client.ServerBusy` as
:class:`~course_lib.deploy.client.PolicyClient`, so :func:`~course_lib.deploy.robot_client.run_episode`
drives a robot through either. gRPC cannot say which process listens on a Unix socket, so the client
checks the socket file's owner instead (the user who bound it) before its first call.

    python -m course_lib.deploy.server --transport grpc --kind dummy --socket /tmp/policy.sock

    with GrpcPolicyClient(socket_path="/tmp/policy.sock") as client:
        result = client.infer(observation, "pick the red cube and place it in the bin")
"""

from __future__ import annotations

import os
from concurrent import futures
from pathlib import Path
from typing import Self

import grpc

from course_lib.deploy.admission import IDLE_TIMEOUT_S
from course_lib.deploy.client import PolicyClientBase, ServerBusy, ServerError, ServerUnavailable
from course_lib.deploy.listening import (
    PRIVATE_SOCKET_EXAMPLE, cannot_listen, prepare_socket_path, require_token_on_tcp, where_to_listen,
)
from course_lib.deploy.policies import ChunkPolicy
from course_lib.deploy.protocol import MAX_MESSAGE_BYTES, Message, decode, describe_address
from course_lib.deploy.service import PolicyService

SERVICE, METHOD = "so100.PolicyServer", "Call"
METHOD_PATH = f"/{SERVICE}/{METHOD}"
"""The one method, as a client names it: a course message in, a course message out."""
WORKER_THREADS = 4
"""Calls answered at once (the policy itself still answers one at a time; health need not wait for it). A call
beyond them is refused at once with ``RESOURCE_EXHAUSTED`` (the client's "busy") rather than queued unseen."""
MESSAGE_LIMITS = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                  ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)]
"""gRPC's own limit (4 MiB by default) set to the protocol's: larger bodies are refused before they are read."""
SERVER_OPTIONS = [*MESSAGE_LIMITS, ("grpc.so_reuseport", 0),  # a second server on a used port fails, not shares it
                  ("grpc.max_connection_idle_ms", int(IDLE_TIMEOUT_S * 1000))]  # a quiet client reconnects by itself
CLIENT_OPTIONS = [*MESSAGE_LIMITS, ("grpc.enable_http_proxy", 0)]  # never through $http_proxy to a robot's server
OWNER_ONLY_UMASK = 0o177
"""The socket file is born with mode 0o600: gRPC listens as soon as it binds, so a chmod after would come late."""
UNAVAILABLE_CODES = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


class GrpcPolicyServer(PolicyService):
    """Serves one :class:`~course_lib.deploy.policies.ChunkPolicy` over gRPC, on a Unix socket or TCP.

    The same arguments and methods as :class:`~course_lib.deploy.server.PolicyServer`: ``start()``
    returns at once, ``serve_forever()`` blocks until :meth:`close` or Ctrl-C; gRPC's own threads
    answer the calls either way.
    """

    def __init__(self, policy: ChunkPolicy, socket_path: str | Path | None = None,
                 tcp: str | tuple[str, int] | None = None, token: str | None = None):
        self.socket_path, tcp_address = where_to_listen(socket_path, tcp)
        super().__init__(policy, token)
        self.tcp_address: tuple[str, int] | None = None
        call = grpc.unary_unary_rpc_method_handler(
            lambda body, context: self.answer_encoded(body, client_gone=lambda: not context.is_active()))
        self._workers = futures.ThreadPoolExecutor(WORKER_THREADS, thread_name_prefix="policy-grpc")
        self._server = grpc.server(self._workers, options=SERVER_OPTIONS, maximum_concurrent_rpcs=WORKER_THREADS,
                                   handlers=[grpc.method_handlers_generic_handler(SERVICE, {METHOD: call})])
        self._started = self._closed = False
        if self.socket_path is not None:
            self._listen_unix(self.socket_path)
        else:
            self._listen_tcp(*tcp_address)

    @property
    def where(self) -> str:
        return f"{describe_address(self.socket_path, self.tcp_address)} over gRPC"

    def start(self) -> Self:
        """Answer calls from now on and return at once (``with GrpcPolicyServer(...).start() as server``)."""
        if not self._started:
            self._started = True
            self._server.start()
        return self

    def serve_forever(self) -> None:
        """Answer calls until :meth:`close` (from another thread) or Ctrl-C."""
        self.start()
        self._server.wait_for_termination()  # it wakes up often enough for Ctrl-C to interrupt it

    def close(self) -> None:
        """Stop at once (calls in flight are cancelled), remove the socket file. Calling it twice is harmless."""
        if self._closed:
            return
        self._closed = True
        self._server.stop(grace=None).wait()
        self._workers.shutdown(wait=False)  # gRPC leaves its threads to their owner; a policy still busy finishes
        if self.socket_path is not None:
            self.socket_path.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _listen_unix(self, path: Path) -> None:
        prepare_socket_path(path)
        previous = os.umask(OWNER_ONLY_UMASK)  # process-wide, so only for the instant of the bind
        try:
            self._server.add_insecure_port(_target(path, None))
        except RuntimeError as error:  # gRPC says only "Failed to bind"
            raise ValueError(f"cannot listen on unix socket {path}: may you write to {path.parent}? Choose another "
                             f"path, e.g. {PRIVATE_SOCKET_EXAMPLE}") from error
        finally:
            os.umask(previous)

    def _listen_tcp(self, host: str, port: int) -> None:
        require_token_on_tcp(host, port, self.token)
        try:
            bound_port = self._server.add_insecure_port(_target(None, (host, port)))
        except RuntimeError as error:
            raise cannot_listen(host, port, "gRPC could not bind it") from error
        self.tcp_address = (host, bound_port)  # the port the system chose, if asked for port 0


class GrpcPolicyClient(PolicyClientBase):
    """Talks to one :class:`GrpcPolicyServer`: :class:`~course_lib.deploy.client.PolicyClient`'s methods over gRPC.

    ``timeout_s`` is each call's deadline, connecting included. Not thread-safe: one client per control loop.
    """

    start_command = "python -m course_lib.deploy.server --transport grpc"

    def __init__(self, socket_path: str | Path | None = None, tcp: str | tuple[str, int] | None = None,
                 token: str | None = None, timeout_s: float = 1.0, server_uid: int | None = None):
        super().__init__(socket_path, tcp, token, timeout_s, server_uid)
        self._channel: grpc.Channel | None = None
        self._call: grpc.UnaryUnaryMultiCallable | None = None

    @property
    def where(self) -> str:
        return f"{super().where} over gRPC"

    def close(self) -> None:
        """Close the channel; the next request opens a new one."""
        if self._channel is not None:
            self._channel.close()
            self._channel = self._call = None

    def _connect(self) -> None:
        if self._channel is None:  # gRPC connects on the first call, not here
            self._check_socket_owner()
            self._channel = grpc.insecure_channel(_target(self.socket_path, self.tcp_address), CLIENT_OPTIONS)
            self._call = self._channel.unary_unary(METHOD_PATH)

    def _exchange(self, request: bytes) -> Message:
        try:
            reply = self._call(request, timeout=self.timeout_s)
        except grpc.RpcError as error:
            raise self._failure(error) from error
        return decode(reply, sender="server", receiver="client")

    def _check_socket_owner(self) -> None:
        """Refuse a socket file another user bound: whoever took the path before your server did."""
        if self.socket_path is None:
            return
        try:
            self._check_owner(self.socket_path.stat().st_uid)
        except FileNotFoundError:  # no server yet: the call says so
            pass

    def _failure(self, error: grpc.RpcError) -> ServerUnavailable | ServerError:
        """What a failed call means: no answer (hold still and retry), or gRPC's "no" (retrying will not help)."""
        code = error.code()
        if code == grpc.StatusCode.RESOURCE_EXHAUSTED:  # every worker busy (this client never sends a body too large)
            return ServerBusy(f"the policy server at {self.where} is busy ({error.details()}): retry in a moment, or "
                              "let fewer clients share it")
        if code not in UNAVAILABLE_CODES:  # e.g. UNIMPLEMENTED from a server that is not ours
            return ServerError(f"the gRPC call to {self.where} failed with {code.name}: {error.details()}")
        # A fresh channel for the next call: this one would wait out gRPC's reconnect backoff (1 s, then longer)
        # before trying a restarted server.
        self.close()
        return self._too_slow() if code == grpc.StatusCode.DEADLINE_EXCEEDED else self._unreachable(error.details())


def _target(socket_path: Path | None, tcp_address: tuple[str, int] | None) -> str:
    """gRPC's name for an address: ``unix:/tmp/policy.sock``, ``127.0.0.1:5555``, ``[::1]:5555``."""
    if socket_path is not None:
        return f"unix:{socket_path}"
    host, port = tcp_address
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
