"""What a policy server lets in under load, so that nothing grows without bound: connections, requests, log lines.

Why a module of its own: these are the server's answers to "too much at once", the same whatever carries
the requests, and each is a small policy with its own numbers, easier to read and to test apart from the
sockets and the requests they protect.

* :class:`ConnectionCap`: at most ``MAX_CONNECTIONS`` clients connected at once, one thread each; one more
  is told "busy" and hung up on. A new connection must send its first request within
  ``FIRST_REQUEST_TIMEOUT_S``, a quiet one is closed after ``IDLE_TIMEOUT_S``, and a message that has begun
  must arrive whole within ``MESSAGE_TIMEOUT_S``.
* :class:`ModelLine`: the model answers one request at a time, first come first served, and at most
  ``MAX_WAITING`` more wait for it; one beyond those, or one whose wait would outlast the timeout its client
  sent, is refused at once with :class:`Busy` (the client's :class:`~course_lib.deploy.client.ServerBusy`:
  retry in a moment).
* :class:`LogLimiter`: one log line per kind of problem at most every ``LOG_INTERVAL_S``, and a count of the
  ones held back.

The numbers are read when they are used, so a test may change them on this module.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from contextlib import contextmanager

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


class Busy(Exception):
    """No room for the request now: the model's queue is full, or the wait would outlast the client's timeout."""


class ConnectionCap:
    """The connections open now, at most ``MAX_CONNECTIONS`` of them."""

    def __init__(self):
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()

    def admit(self, connection: socket.socket) -> bool:
        """Count ``connection`` in and return ``True``, or ``False`` if ``MAX_CONNECTIONS`` are open already."""
        with self._lock:
            if len(self._open) < MAX_CONNECTIONS:
                self._open.add(connection)
                return True
        return False

    def refusal(self) -> str:
        """What a connection beyond the cap is told."""
        return (f"{MAX_CONNECTIONS} clients are connected already: retry in a moment, or stop the clients you "
                "do not need")

    def discard(self, connection: socket.socket) -> None:
        """``connection`` is over: it no longer counts."""
        with self._lock:
            self._open.discard(connection)

    def open_now(self) -> list[socket.socket]:
        """The connections open at this instant."""
        with self._lock:
            return list(self._open)

    def __len__(self) -> int:
        with self._lock:
            return len(self._open)


class LogLimiter:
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


class ModelLine:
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

    def longest_wait_s(self, received: float, timeout_s: float | None) -> float | None:
        """How long a request received at ``received`` may wait: as long as it takes (``None``) if its client sent
        no timeout, else until its answer would leave later than ``ANSWER_BY_FRACTION`` of it (0: only if the
        model is free)."""
        if timeout_s is None:
            return None
        return max(0.0, received + ANSWER_BY_FRACTION * timeout_s - self.compute_s - time.monotonic())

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
