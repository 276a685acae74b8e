"""The control loop's inference thread: requests to the policy server that never block a tick, an outage said once.

Why a module of its own: two control loops share it, the course's own
(:class:`~course_lib.deploy.robot_client.ControlLoop`) and the ROS 2 node's
(:mod:`course_lib.deploy.ros2_node`); what they share must sit below both, not inside one of them.

It sends the newest observation to the policy server whenever the loop offers one and no request is in
flight, and hands each chunk back with the step of the observation it answers. When the server is
unreachable (:class:`~course_lib.deploy.client.ServerUnavailable`: crashed, restarting, too slow) it says
so once, asks again every ``RETRY_INTERVAL_S`` and says when the server answers again; when the server
refuses (:class:`~course_lib.deploy.client.ServerError`), the same request would fail forever, so the
error is kept for the loop to raise (:func:`raise_if_failed`).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

from course_lib.deploy.client import InferResult, PolicyClient, ServerError, ServerUnavailable
from course_lib.deploy.robots import Observation

DEFAULT_REQUEST_WHEN_REMAINING = 10
"""Ask for the next chunk when fewer steps than this are planned: 10 steps are 0.33 s at 30 Hz, room
for a model (plus transport) that needs up to about 0.3 s. Give a slower model more."""
RETRY_INTERVAL_S = 0.5
"""How often an unreachable server is asked again: soon enough to resume quickly after a restart,
rarely enough not to flood the log or the network."""


class InferenceThread:
    """Sends one observation at a time to the server and hands each chunk to ``on_chunk``.

    ``offer`` never blocks the control loop: it hands over the observation only when no request
    is in flight (otherwise it returns ``False``), and the request itself runs on this thread.
    """

    def __init__(self, client: PolicyClient, instruction: str,
                 on_chunk: Callable[[InferResult, int], None], say: Callable[[str], None]):
        self.client, self.instruction, self.on_chunk, self.say = client, instruction, on_chunk, say
        self.server_down = False
        self.error: Exception | None = None
        self._idle = threading.Event()
        self._idle.set()
        self._stopping = threading.Event()
        self._jobs: queue.Queue[tuple[Observation, int] | None] = queue.Queue()
        self._down_since = 0.0
        self._thread = threading.Thread(target=self._serve, name="inference", daemon=True)
        self._thread.start()

    def offer(self, observation: Observation, step: int) -> bool:
        """Send ``observation`` (taken at ``step``) unless a request is in flight; whether it was sent."""
        if not self._idle.is_set() or self.error is not None:
            return False
        self._idle.clear()
        self._jobs.put((observation, step))
        return True

    def close(self) -> None:
        """Stop after the request in flight (the client's ``timeout_s`` bounds the wait)."""
        self._stopping.set()
        self._jobs.put(None)
        self._thread.join()

    def _serve(self) -> None:
        while (job := self._jobs.get()) is not None:
            try:
                self._request(*job)
            except Exception as error:  # handed to the control loop, which stops and raises it
                self.error = error
            finally:
                self._idle.set()

    def _request(self, observation: Observation, step: int) -> None:
        try:
            result = self.client.infer(observation, self.instruction)
        except ServerUnavailable as error:
            self._mark_down(error)
            self._stopping.wait(RETRY_INTERVAL_S)  # stay busy: the loop offers no observation until then
            return
        if self.server_down:
            self.server_down = False
            self.say(f"the policy server answers again after {time.monotonic() - self._down_since:.1f} s: "
                     "executing its actions")
        self.on_chunk(result, step)

    def _mark_down(self, error: ServerUnavailable) -> None:
        if self.server_down:
            return  # said once per outage: one line per retry would bury it
        self.server_down, self._down_since = True, time.monotonic()
        self.say(f"{error} The arm finishes the actions already planned, then holds still; "
                 f"retrying every {RETRY_INTERVAL_S:g} s.")


def raise_if_failed(inference: InferenceThread) -> None:
    """Raise what stopped the inference thread, if anything did; a refusal says the loop stopped and why."""
    error = inference.error
    if isinstance(error, ServerError):
        raise ServerError(f"the policy server refused the request: {error} -- the control loop stopped "
                          "(the arm holds its last command); fix the cause, then start the episode again")
    if error is not None:
        raise error
