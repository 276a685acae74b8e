"""Where a policy server listens, and who may reach it there: the rules every transport shares.

Why a module of its own: the course's sockets (:mod:`course_lib.deploy.server`) and gRPC
(:mod:`course_lib.deploy.grpc_transport`) listen in the same places under the same rules, and
neither transport should have to import the other to follow them. The rules:

* exactly one place: a Unix socket path, or a TCP ``(host, port)``;
* a Unix socket path short enough for ``sockaddr_un``, in a folder that exists; a stale socket file a
  killed server left behind is removed, but never one a live server listens on, nor another user's;
* TCP only with a shared token of at least ``MIN_TOKEN_CHARS`` characters, on 127.0.0.1 too: a port,
  unlike a socket file, has no owner, so without one every user and program of the machine could ask
  for robot actions.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import stat
from pathlib import Path

from course_lib.deploy.protocol import describe_address, parse_tcp_address

MAX_SOCKET_PATH_BYTES = 107  # sockaddr_un holds 108 bytes, the last one a NUL
TOKEN_ENVIRONMENT = "POLICY_SERVER_TOKEN"
MIN_TOKEN_CHARS = 16
"""A shorter token can be guessed; ``secrets.token_urlsafe(24)`` makes one of 32 characters."""
MAKE_TOKEN = 'python -c "import secrets; print(secrets.token_urlsafe(24))"'
PRIVATE_SOCKET_EXAMPLE = "$XDG_RUNTIME_DIR/policy.sock"
"""A socket path in a folder only its user may write: nobody else can take the name first."""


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
