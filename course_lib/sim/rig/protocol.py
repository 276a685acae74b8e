"""The rig's control protocol: one JSON object per line, each way.

A request names its command and arguments (``{"cmd": "truth", "arm": "follower"}``); the reply
is an object with the results, or ``{"error": "..."}``. A reply that carries binary data (a
camera frame) says how many bytes follow its line in ``nbytes``. JSON rather than pickle: a
program that connects to the socket can ask the rig for things, never make it run code.
"""

from __future__ import annotations

import json
from typing import Any, BinaryIO

MAX_LINE_BYTES = 1 << 20  # far above any request; a longer line is refused, not buffered forever


def write_message(stream: BinaryIO, message: dict[str, Any], payload: bytes = b"") -> None:
    """Send ``message`` as one line, then ``payload`` (its length goes into ``nbytes``)."""
    if payload:
        message = {**message, "nbytes": len(payload)}
    stream.write(json.dumps(message).encode() + b"\n" + payload)
    stream.flush()


def read_message(stream: BinaryIO) -> tuple[dict[str, Any], bytes] | None:
    """The next message and its payload; ``None`` once the other side has closed the connection."""
    line = stream.readline(MAX_LINE_BYTES)
    if not line:
        return None
    if not line.endswith(b"\n"):
        raise ValueError(f"message longer than {MAX_LINE_BYTES} bytes, or cut off")
    message = json.loads(line)
    if not isinstance(message, dict):
        raise ValueError(f"a message must be a JSON object, got {line[:80]!r}")
    nbytes = int(message.get("nbytes", 0))
    payload = stream.read(nbytes) if nbytes else b""
    if len(payload) < nbytes:
        raise ConnectionError("the connection closed in the middle of a message")
    return message, payload
