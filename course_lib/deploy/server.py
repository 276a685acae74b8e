"""The policy in its own process, on the course's own sockets: observations in, a chunk of actions out.

Why a separate process: the model may need a GPU machine while the robot's control loop runs next to
the arm, and a crash or a slow step of the model must not take the control loop with it. What is
answered, and every check on it, is :class:`~course_lib.deploy.service.PolicyService`'s; this module
holds the serving: :class:`PolicyServer` listens, gives each connection a thread, reads requests with
:mod:`course_lib.deploy.protocol`'s framing and sends the service's replies; and the command line.

A message that breaks the protocol gets an ``error`` reply, and then its connection is closed, since the
stream is out of step. Under load, nothing grows without bound (:mod:`course_lib.deploy.admission`): a slow
or broken client never holds up the others, but at most ``MAX_CONNECTIONS`` are connected at once (one
more is told "busy" and hung up on); a new connection must send its first request within
``FIRST_REQUEST_TIMEOUT_S``, a quiet one is closed after ``IDLE_TIMEOUT_S`` (the client reconnects by
itself), and a message that has begun must arrive whole within ``MESSAGE_TIMEOUT_S``. A request whose
client hung up while it waited for the model is dropped before the model sees it.

Where it listens (:mod:`course_lib.deploy.listening`): a Unix socket (only its owner may connect: mode
0o600; and the client checks that the process listening runs as its own user), or TCP with a shared token
of at least ``MIN_TOKEN_CHARS`` characters that every request must carry, checked before the request's
payload is read. The token is needed on 127.0.0.1 too: a port, unlike a socket file, has no owner. The
token proves who asks, it does not encrypt: across an untrusted network, use an SSH tunnel or a VPN.

    python -m course_lib.deploy.server --kind act --policy outputs/act/checkpoints/last/pretrained_model \\
        --socket "$XDG_RUNTIME_DIR/policy.sock"

``--transport grpc`` carries the same messages as the bodies of gRPC calls instead
(:mod:`course_lib.deploy.grpc_transport`, imported only then); what is answered, and how, is
:class:`PolicyService`'s either way. SIGTERM stops either as Ctrl-C does: clients are hung up on and the
socket file is removed.
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import socket
import socketserver
import sys
import threading
import time
from pathlib import Path
from typing import Any

from course_lib import cli
from course_lib.deploy import admission
from course_lib.deploy.admission import LISTEN_BACKLOG, ConnectionCap
from course_lib.deploy.listening import (
    MIN_TOKEN_CHARS, PRIVATE_SOCKET_EXAMPLE, TOKEN_ENVIRONMENT, cannot_listen, prepare_socket_path,
    require_token_on_tcp, where_to_listen,
)
from course_lib.deploy.policies import POLICY_KINDS, ChunkPolicy, load_chunk_policy
from course_lib.deploy.protocol import BUSY, ProtocolError, describe_address, recv_message
from course_lib.deploy.service import BadRequest, PolicyService, busy_reply, error_reply
from course_lib.scheduling import normal_priority

POLL_INTERVAL_S = 0.1  # how soon close() stops the accept loop
LINGER_S = 0.5  # after refusing a broken message: how long to wait for the client to read the refusal
TRANSPORTS = ("course", "grpc")


class _UnixServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True  # a client that never hangs up must not keep the server from exiting
    request_queue_size = LISTEN_BACKLOG


class _TCPServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True  # a restarted server can listen again at once on the same port
    request_queue_size = LISTEN_BACKLOG


class _TCP6Server(_TCPServer):
    address_family = socket.AF_INET6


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
        self._connections = ConnectionCap()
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
        for connection in self._connections.open_now():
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
        if self._connections.admit(connection):
            return True
        message = self._connections.refusal()
        self._note(BUSY, f"refused a connection: {message}")
        try:
            connection.setblocking(False)  # the accept loop must never wait for one client
            connection.send(busy_reply(message))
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
            connection.settimeout(admission.FIRST_REQUEST_TIMEOUT_S)
            while not self._closed and self._answer_next(connection):  # accepted just as close() ran: hang up
                connection.settimeout(admission.IDLE_TIMEOUT_S)
        finally:
            self._connections.discard(connection)

    def _answer_next(self, connection: socket.socket) -> bool:
        """Read one request and answer it; ``False`` once the connection is over."""
        try:
            request = recv_message(connection, sender="client", receiver="server", check_header=self.authenticate,
                                   message_timeout_s=admission.MESSAGE_TIMEOUT_S)
        except (ProtocolError, BadRequest) as error:  # BadRequest: no token or a wrong one, before the payload
            kind, message = ("bad message", f"bad message: {error}") if isinstance(error, ProtocolError) \
                else (error.kind, str(error))
            self._note(kind, f"refused a message and hung up: {message}")
            if _send(connection, error_reply(message)):
                _linger(connection)
            return False  # the rest of the stream cannot be trusted to start where a message starts
        except OSError:  # the client hung up (cleanly or not), went quiet, or close() hung up on it
            return False
        reply = self.answer(request, lambda: _client_gone(connection))
        return reply is not None and _send(connection, reply)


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
        # Ctrl-C, and kill/systemd/docker stop, both end in the same clean-up. Installed here, not assumed: a
        # process started in the background of a script (``cmd &``) inherits SIGINT *ignored*, and Python keeps it
        # ignored, so ServerProcess.stop()'s Ctrl-C would go unheard and the server be killed, its socket left behind.
        previous = {number: signal.signal(number, _interrupt) for number in (signal.SIGINT, signal.SIGTERM)}
        try:
            print(f"serving the {server.policy_name} policy (chunks of {policy.chunk_size} actions){note} on "
                  f"{server.where}", flush=True)
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            for number, handler in previous.items():
                signal.signal(number, handler)
    return 0


def _interrupt(_signal_number: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def _server_class(transport: str) -> type[PolicyService]:
    if transport == "grpc":
        # Late, so that the socket server never loads grpc; no circle: grpc_transport builds on service, not here.
        from course_lib.deploy.grpc_transport import GrpcPolicyServer

        return GrpcPolicyServer
    return PolicyServer


if __name__ == "__main__":
    sys.exit(cli.run(main))
