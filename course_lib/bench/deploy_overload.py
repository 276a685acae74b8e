"""The overload run of ``python -m course_lib.bench deploy``: many clients against one slow policy server.

**Overload** (``--overload-seconds``, default 3): ``--overload-clients`` (default 50) clients, each on its own
thread with the default ``timeout_s`` of 1 s, ask back to back for chunks from ``python -m
course_lib.deploy.server --kind dummy --delay-s 0.03`` (a separate process, as on a robot; 33 chunks/s at
most, far fewer than the clients ask for). A client told "busy" waits 50 ms, as the control loop does
before it retries; so does one that got no answer.

- ``overload_clients``, ``overload_tries``: clients, and requests they sent in all;
- ``overload_answered_fraction``, ``overload_busy_fraction``, ``overload_failed_fraction``: of the tries,
  those answered with a chunk, those told "busy, retry" (both within the client's timeout) and those
  neither (a timeout, a refused connection);
- ``overload_p99_ms`` (of the answered tries' round trips) against ``overload_single_p99_ms`` (one client
  alone, same server, before the load);
- ``overload_after_load_ms``: the first request of a new client once the load has stopped;
- ``overload_server_threads_peak``, ``overload_server_rss_growth_mb``: the server process during the load
  (from ``/proc``; ``nan`` elsewhere).

Its own module because it measures another thing than the rest of the benchmark: not what a request
costs, but whether the server stays answerable when asked far more than it can serve.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from course_lib.deploy.client import PolicyClient, ServerBusy, ServerUnavailable
from course_lib.deploy.server_process import start_server_process

OVERLOAD_DELAY_S = 0.03
"""The overloaded dummy's compute per chunk, about a small ACT's on a CPU: 33 chunks/s for all the clients together."""
OVERLOAD_TIMEOUT_S = 1.0
"""Each overloading client's ``timeout_s``: ``PolicyClient``'s default."""
OVERLOAD_RETRY_S = 0.05
"""A client's pause after "busy" or no answer (the control loop retries after such a pause too)."""
SINGLE_CLIENT_REQUESTS = 100


@dataclass(frozen=True)
class Requests:
    """What every client sends, in turn: observations (a frame that never changes would flatter a cache)."""

    observations: list[dict[str, np.ndarray]]
    instruction: str


@dataclass
class Outcomes:
    """What the overloading clients got: answered round trips (ms), and counts of the other outcomes."""

    answered_ms: list[float] = field(default_factory=list)
    busy: int = 0
    failed: int = 0

    @property
    def tries(self) -> int:
        return len(self.answered_ms) + self.busy + self.failed


def overload_lines(scratch: Path, clients: int, seconds: float, requests: Requests) -> dict[str, object]:
    """The ``overload_*`` lines (name → value, in print order) of one run against a fresh server process."""
    with start_server_process("dummy", socket_path=scratch / "overload.sock", min_compute_s=OVERLOAD_DELAY_S,
                              log_dir=scratch) as server:
        single = Outcomes()
        _ask_until(server.socket_path, requests, SINGLE_CLIENT_REQUESTS, float("inf"), single)
        peak = _ProcessPeak(server.pid)
        outcomes = overload(server.socket_path, clients, seconds, requests)
        peak.stop()
        start = time.perf_counter()
        with PolicyClient(socket_path=server.socket_path, timeout_s=60.0) as client:
            client.infer(requests.observations[0], requests.instruction)
        after_ms = 1000 * (time.perf_counter() - start)
    return _lines(clients, outcomes, single, after_ms, peak)


def _lines(clients: int, outcomes: Outcomes, single: Outcomes, after_ms: float, peak: _ProcessPeak) -> dict[str, object]:
    tries = max(outcomes.tries, 1)
    return {
        "overload_clients": clients,
        "overload_tries": outcomes.tries,
        "overload_answered_fraction": f"{len(outcomes.answered_ms) / tries:.3f}",
        "overload_busy_fraction": f"{outcomes.busy / tries:.3f}",
        "overload_failed_fraction": f"{outcomes.failed / tries:.3f}",
        "overload_p99_ms": f"{np.percentile(outcomes.answered_ms, 99):.2f}" if outcomes.answered_ms else "nan",
        "overload_single_p99_ms": f"{np.percentile(single.answered_ms, 99):.2f}",
        "overload_after_load_ms": f"{after_ms:.1f}",
        "overload_server_threads_peak": peak.threads,
        "overload_server_rss_growth_mb": peak.rss_growth_mb,
    }


def overload(socket_path: Path, clients: int, seconds: float, requests: Requests) -> Outcomes:
    """``clients`` threads asking back to back for ``seconds``; what they got, all together."""
    stop_at, each = time.monotonic() + seconds, [Outcomes() for _ in range(clients)]  # one each: no lock needed
    threads = [threading.Thread(target=_ask_until, args=(socket_path, requests, None, stop_at, own), daemon=True)
               for own in each]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return Outcomes([ms for own in each for ms in own.answered_ms], sum(own.busy for own in each),
                    sum(own.failed for own in each))


def _ask_until(socket_path: Path, requests: Requests, count: int | None, stop_at: float, outcomes: Outcomes) -> None:
    """One client: ``count`` requests (``None``: any number) until ``stop_at`` (``time.monotonic()``)."""
    with PolicyClient(socket_path=socket_path, timeout_s=OVERLOAD_TIMEOUT_S) as client:
        for observation in itertools.islice(itertools.cycle(requests.observations), count):
            if time.monotonic() >= stop_at:
                return
            try:
                outcomes.answered_ms.append(client.infer(observation, requests.instruction).round_trip_ms)
                continue
            except ServerBusy:
                outcomes.busy += 1
            except ServerUnavailable:
                outcomes.failed += 1
            time.sleep(OVERLOAD_RETRY_S)


class _ProcessPeak:
    """The most threads, and the growth of resident memory, of process ``pid`` until :meth:`stop` (Linux)."""

    def __init__(self, pid: int):
        self.status = Path(f"/proc/{pid}/status")
        self.threads: int | str = "nan"
        self.rss_growth_mb: float | str = "nan"
        if not self.status.exists():
            return
        self._rss_start_kb, self.threads, self._stopping = self._read()[1], 0, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self.status.exists():
            self._stopping.set()
            self._thread.join()
            self.rss_growth_mb = f"{(self._read()[1] - self._rss_start_kb) / 1024:.1f}"

    def _watch(self) -> None:
        while not self._stopping.wait(0.05):
            self.threads = max(self.threads, self._read()[0])

    def _read(self) -> tuple[int, int]:
        """The process's threads and resident memory (kB)."""
        fields = dict(line.split(":", 1) for line in self.status.read_text().splitlines())
        return int(fields["Threads"]), int(fields["VmRSS"].split()[0])
