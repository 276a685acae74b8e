"""The policy server's wire format: a small JSON header, then numpy arrays as raw bytes.

One message on the wire::

    4 bytes    the header's length, big-endian
    header     UTF-8 JSON: {"v": 1, "type": "infer", ...fields..., "arrays": [{"name", "dtype", "shape", "nbytes"}]}
    payload    the arrays' bytes (C order, little-endian), one after the other in the header's order

Why not pickle: unpickling runs whatever code the bytes ask for, so anyone who can reach the socket
could take over the process that drives the robot. Here the receiver only ever parses JSON and copies
bytes into arrays of a dtype it allows and a shape it has checked; a malformed message is refused with a
:class:`ProtocolError` that names the problem. Every length is checked against a limit *before* the
bytes are read, and memory grows only as bytes actually arrive, so neither a hostile length nor a peer
that announces 32 MiB and sends ten bytes makes the receiver allocate what it announced.

An ``error`` reply carries a ``message``; one whose ``code`` is :data:`BUSY` says that the server is up
but has no room for the request now, and that the same request a moment later will do.
"""

from __future__ import annotations

import ipaddress
import json
import math
import reprlib
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

PROTOCOL_VERSION = 1
MAX_HEADER_BYTES = 64 * 1024
"""Far above any real header (a few hundred bytes); a longer one is refused unread."""
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
"""Header plus payload: room for several 1080p RGB frames, far below what would hurt the server."""
DTYPES = ("uint8", "float32", "float64", "int64", "bool")
"""The only array types that travel: camera frames, joints and actions, counters, masks."""
RESERVED_KEYS = ("v", "type", "arrays")
"""Header keys the protocol itself uses; a message's fields may not take them."""
BUSY = "busy"
"""The ``code`` of an ``error`` reply from a server with more requests than it can answer in time: retry."""
RECV_CHUNK_BYTES = 1024 * 1024
"""The most one ``recv`` asks for: what a message announces is allocated as it arrives, never ahead."""

_LENGTH = struct.Struct(">I")


class ProtocolError(ValueError):
    """A message that breaks the protocol: too large, not JSON, an unknown dtype, lengths that disagree."""


class ConnectionClosed(ConnectionError):
    """The other side hung up cleanly between two messages (not in the middle of one)."""


@dataclass
class Message:
    """One decoded message: its type (``"infer"``, ``"error"``…), its JSON fields and its arrays."""

    kind: str
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def parse_tcp_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (an IPv4 address, a host name, or an IPv6 address as ``[::1]:5555``) as ``(host, port)``."""
    host, separator, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not separator or not host or not port.isdigit() or int(port) > 65535 or (":" in host and not _is_ipv6(host)):
        raise ValueError(f"{text!r} is not a TCP address: write HOST:PORT, e.g. 127.0.0.1:5555 or [::1]:5555")
    return host, int(port)


def describe_address(socket_path: Path | None, tcp_address: tuple[str, int] | None) -> str:
    """Where a server listens, for people: ``unix socket /tmp/policy.sock``, ``tcp 127.0.0.1:5555``, ``tcp [::1]:80``."""
    if socket_path is not None:
        return f"unix socket {socket_path}"
    host, port = tcp_address
    return f"tcp [{host}]:{port}" if ":" in host else f"tcp {host}:{port}"


def _is_ipv6(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).version == 6
    except ValueError:
        return False


def encode(kind: str, fields: dict[str, Any] | None = None, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """The bytes of one message, ready for ``sendall``; refuses what the receiver would refuse."""
    fields, arrays = fields or {}, arrays or {}
    clashing = sorted(set(fields) & set(RESERVED_KEYS))
    if clashing:
        raise ProtocolError(f"fields {clashing} clash with the protocol's own header keys {list(RESERVED_KEYS)}")
    wire = {name: _on_the_wire(name, array) for name, array in arrays.items()}
    specs = [{"name": name, "dtype": array.dtype.name, "shape": list(array.shape), "nbytes": array.nbytes}
             for name, array in wire.items()]
    try:
        header = json.dumps({"v": PROTOCOL_VERSION, "type": kind, **fields, "arrays": specs}).encode()
    except (TypeError, ValueError, RecursionError) as error:
        raise ProtocolError(f"the fields of a {kind!r} message are not JSON: {error}") from None
    _check_sizes(len(header), sum(array.nbytes for array in wire.values()))
    return b"".join([_LENGTH.pack(len(header)), header, *(array.tobytes() for array in wire.values())])


def send_message(sock: socket.socket, kind: str, fields: dict[str, Any] | None = None,
                 arrays: dict[str, np.ndarray] | None = None) -> None:
    """Encode and send one message (all of it, or an ``OSError``)."""
    sock.sendall(encode(kind, fields, arrays))


def recv_message(sock: socket.socket, sender: str = "the peer", receiver: str = "this side",
                 check_header: Callable[[dict[str, Any]], None] | None = None,
                 message_timeout_s: float | None = None) -> Message:
    """Read exactly one message; ``sender``/``receiver`` name the two sides in a version error.

    ``check_header`` sees the header (``type`` and fields) before a byte of the payload is read, and may
    raise to refuse it: a server checks the token there, so an unauthenticated peer never gets it to read,
    let alone hold, a payload. With ``message_timeout_s``, the whole message must arrive within that many
    seconds of its first byte (``TimeoutError`` otherwise): a peer that trickles bytes holds nothing for
    long. The wait for that first byte is the socket's own timeout, as always.

    Raises :class:`ConnectionClosed` if the peer hung up before a new message began, ``ConnectionError``
    if it hung up in the middle of one, :class:`ProtocolError` if the message breaks the protocol (the
    stream is then out of step: close the connection).
    """
    first = _recv_exactly(sock, 1, between_messages=True)
    deadline = None if message_timeout_s is None else time.monotonic() + message_timeout_s
    timeout = sock.gettimeout()
    try:
        (header_bytes,) = _LENGTH.unpack(first + _recv_exactly(sock, _LENGTH.size - 1, deadline=deadline))
        _check_sizes(header_bytes, 0)
        header, specs, payload_bytes = _header_and_specs(_recv_exactly(sock, header_bytes, deadline=deadline),
                                                         sender, receiver)
        if check_header is not None:
            check_header(header)
        payload = _recv_exactly(sock, payload_bytes, deadline=deadline)
    finally:
        sock.settimeout(timeout)
    return Message(kind=header.pop("type"), fields=header, arrays=_arrays(payload, specs))


def decode(data: bytes, sender: str = "the peer", receiver: str = "this side") -> Message:
    """The one message that is all of ``data``, with :func:`recv_message`'s checks.

    For a transport that delivers whole messages (a gRPC call's body): its framing already says where a
    message ends, so the length the message announces must match the bytes that arrived, exactly.
    """
    if len(data) < _LENGTH.size:
        raise ProtocolError(f"a message of {len(data)} bytes is shorter than its {_LENGTH.size}-byte length prefix")
    (header_bytes,) = _LENGTH.unpack_from(data)
    _check_sizes(header_bytes, 0)
    header_end = _LENGTH.size + header_bytes
    if len(data) < header_end:  # said before parsing: a cut header is not "bad JSON"
        raise ProtocolError(f"the message announces at least {header_end} bytes (its header) but {len(data)} "
                            "arrived: it was cut short")
    header, specs, payload_bytes = _header_and_specs(data[_LENGTH.size:header_end], sender, receiver)
    if len(data) != header_end + payload_bytes:
        raise ProtocolError(f"the message announces {header_end + payload_bytes} bytes but {len(data)} arrived: "
                            "it was cut short or has bytes after its end")
    payload = bytearray(memoryview(data)[header_end:])  # a copy: writable arrays, as recv_message gives
    return Message(kind=header.pop("type"), fields=header, arrays=_arrays(payload, specs))


def _on_the_wire(name: str, array: np.ndarray) -> np.ndarray:
    """``array`` as it travels: an allowed dtype, little-endian, C order (so its bytes need no description)."""
    dtype = np.asarray(array).dtype.name
    if dtype not in DTYPES:
        raise ProtocolError(f"array {name!r} has dtype {dtype}, which the protocol does not carry; "
                            f"convert it to one of {', '.join(DTYPES)}")
    return np.asarray(array, dtype=_wire_dtype(dtype), order="C")  # unlike ascontiguousarray, keeps 0-d arrays 0-d


def _wire_dtype(name: str) -> np.dtype:
    """Little-endian on the wire, whatever the machine: both sides then agree on every byte."""
    return np.dtype(name).newbyteorder("<")


def _check_sizes(header_bytes: int, payload_bytes: int) -> None:
    if header_bytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"message header of {header_bytes} bytes exceeds the limit of {MAX_HEADER_BYTES} bytes")
    total = _LENGTH.size + header_bytes + payload_bytes
    if total > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {total} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes: "
                            "send smaller camera frames (resize them to what the policy expects)")


def _recv_exactly(sock: socket.socket, n_bytes: int, between_messages: bool = False,
                  deadline: float | None = None) -> bytearray:
    """``n_bytes`` bytes, however the kernel splits them: one ``recv`` may return any part of a message.

    The buffer grows with what arrives (at most :data:`RECV_CHUNK_BYTES` a call), so a length that
    promises more than the peer sends costs only what it sent. ``deadline`` (``time.monotonic()``):
    all of them by then, or ``TimeoutError``.
    """
    buffer = bytearray()
    while len(buffer) < n_bytes:
        if deadline is not None:
            _wait_at_most(sock, deadline, len(buffer), n_bytes)
        chunk = sock.recv(min(n_bytes - len(buffer), RECV_CHUNK_BYTES))
        if not chunk:
            if between_messages and not buffer:
                raise ConnectionClosed("the other side closed the connection")
            raise ConnectionError(f"the connection closed in the middle of a message ({len(buffer)} of {n_bytes} "
                                  "bytes)")
        buffer += chunk
    return buffer


def _wait_at_most(sock: socket.socket, deadline: float, received: int, n_bytes: int) -> None:
    """Let the next ``recv`` wait only until ``deadline``; past it, ``TimeoutError``."""
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError(f"the message did not arrive in time ({received} of {n_bytes} bytes of one part)")
    sock.settimeout(left)


def _header_and_specs(data: bytes | bytearray, sender: str,
                      receiver: str) -> tuple[dict[str, Any], list[dict[str, Any]], int]:
    """The checked header, its arrays' descriptions, and how many payload bytes they take."""
    header = _parse_header(data, sender, receiver)
    specs = _check_specs(header.pop("arrays"))
    payload_bytes = sum(spec["nbytes"] for spec in specs)
    _check_sizes(len(data), payload_bytes)
    return header, specs, payload_bytes


def _parse_header(data: bytes | bytearray, sender: str, receiver: str) -> dict[str, Any]:
    try:
        header = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ProtocolError(f"bad JSON in the message header ({error}): is the other side a course_lib.deploy "
                            f"peer? It starts {bytes(data[:40])!r}") from None
    except RecursionError:  # "[[[[…" a few thousand deep: too deep for the parser, not a crash of the receiver
        raise ProtocolError("the message header nests lists or objects too deeply to parse: a course_lib.deploy "
                            f"header is flat. It starts {bytes(data[:40])!r}") from None
    if not isinstance(header, dict) or "v" not in header:
        raise ProtocolError("the header is not a course_lib.deploy message (no protocol version 'v'): "
                            f"{reprlib.repr(header)}")
    if header["v"] != PROTOCOL_VERSION:
        raise ProtocolError(f"{sender} speaks v{header['v']}, {receiver} v{PROTOCOL_VERSION}: upgrade the older "
                            "side so both run the same course_lib")
    if not isinstance(header.get("type"), str) or not isinstance(header.get("arrays"), list):
        raise ProtocolError("the header needs a string 'type' and a list 'arrays'")
    del header["v"]
    return header


def _check_specs(specs: list[Any]) -> list[dict[str, Any]]:
    names = [_check_spec(spec)["name"] for spec in specs]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ProtocolError(f"arrays {repeated} appear more than once in one message")
    return specs


def _check_spec(spec: Any) -> dict[str, Any]:
    """One array's description, checked so that its bytes can only become exactly that array."""
    if not isinstance(spec, dict) or not {"name", "dtype", "shape", "nbytes"} <= spec.keys():
        raise ProtocolError(f"an array description needs name, dtype, shape and nbytes, got {reprlib.repr(spec)}")
    name, dtype, shape, nbytes = spec["name"], spec["dtype"], spec["shape"], spec["nbytes"]
    if not isinstance(name, str):
        raise ProtocolError(f"an array's name must be a string, got {name!r}")
    if dtype not in DTYPES:
        raise ProtocolError(f"array {name!r} has unknown dtype {dtype!r}; allowed: {', '.join(DTYPES)}")
    if not isinstance(shape, list) or not all(type(size) is int and size >= 0 for size in shape):
        raise ProtocolError(f"array {name!r} has shape {shape!r}; a shape is a list of non-negative integers")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if type(nbytes) is not int or nbytes != expected:
        raise ProtocolError(f"array {name!r} announces {nbytes!r} bytes, but {dtype} of shape {tuple(shape)} "
                            f"takes {expected}")
    return spec


def _arrays(payload: bytearray, specs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Views into ``payload`` (writable, no copy) with the announced dtype and shape."""
    arrays, offset = {}, 0
    for spec in specs:
        count = math.prod(spec["shape"])
        flat = np.frombuffer(payload, dtype=_wire_dtype(spec["dtype"]), count=count, offset=offset)
        arrays[spec["name"]] = flat.reshape(spec["shape"])
        offset += spec["nbytes"]
    return arrays
