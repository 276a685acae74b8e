"""The robot's side of asynchronous chunking: a 30 Hz control loop that never waits for the model.

A policy such as ACT answers one observation with a *chunk*, the next K actions. Run synchronously
(observe, infer, execute, repeat), the arm stands still while the model thinks; a model that takes
80 ms per chunk caps control at 12.5 Hz. Here two threads share the work:

* the **control loop** (the caller's thread) ticks at ``fps``: it reads the robot, pops the action
  planned for this step from a :class:`~course_lib.deploy.chunking.ChunkQueue`, passes it through
  the :class:`~course_lib.deploy.safety.SafetyFilter` and sends it. With nothing planned for the
  step it *holds*: it sends the last command again.
* the **inference thread** sends the newest observation to the policy server whenever fewer than
  ``request_when_remaining`` steps are left in the queue and no request is in flight. The chunk
  that comes back is added with ``start_step`` = the step of the observation it answers, so the
  actions for steps that passed while the model computed are skipped, not executed late.

The arm then moves at ``fps`` as long as a chunk lasts longer than one inference; the *effective
control rate* (ticks with a fresh action per second) exceeds the *policy inference rate*.

When the server fails, the loop goes on ticking. Unreachable
(:class:`~course_lib.deploy.client.ServerUnavailable`: crashed, restarting, too slow): it executes what is
left of the queue, then holds, says so once, asks again every ``RETRY_INTERVAL_S`` and resumes as soon as
a chunk arrives. Refused (:class:`~course_lib.deploy.client.ServerError`: a camera at the wrong size, a
policy that crashed): the same request would fail forever, so the loop stops with the server's message.

This module holds the loop and :func:`run_episode`; around it: the arms and clocks it drives
(:mod:`course_lib.deploy.robots`), the inference thread it shares with the ROS 2 node
(:mod:`course_lib.deploy.inference_thread`), and what a run records and what is read from that
(:mod:`course_lib.deploy.trace`).

    from course_lib.deploy.robots import SimRobot
    from course_lib.deploy.trace import plot_timeline

    robot = SimRobot(seed=0, cube_color="red")
    with PolicyClient(socket_path="/tmp/policy.sock") as client:
        result = run_episode(client, robot, "pick the red cube and place it in the bin", seconds=10)
    print(result)
    plot_timeline(result.trace)
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from course_lib.deploy.chunking import ChunkQueue, EmaSmoother
from course_lib.deploy.client import InferResult, PolicyClient
from course_lib.deploy.inference_thread import DEFAULT_REQUEST_WHEN_REMAINING, InferenceThread, raise_if_failed
from course_lib.deploy.robots import DEFAULT_FPS, Observation, RobotAdapter
from course_lib.deploy.safety import SafetyFilter
from course_lib.deploy.trace import ChunkArrival, EpisodeResult, Tick, Trace, summarize

logger = logging.getLogger(__name__)


# ── The control loop ────────────────────────────────────────────────────────────────────────


class ControlLoop:
    """Executes a policy server's chunks on ``robot`` at ``fps``, through ``safety``; see the module docstring.

    ``aggregation`` combines chunks that overlap (see :class:`~course_lib.deploy.chunking.ChunkQueue`);
    ``ema_alpha`` smooths the actions before the safety filter (``None``: no smoothing). ``on_tick``,
    if given, is called after each tick with that tick's observation (to log it, see
    :class:`~course_lib.deploy.episode_log.DeploymentLogger`).

    A robot that reports its contact force (:class:`~course_lib.deploy.robots.ContactSensing`, e.g.
    :class:`~course_lib.deploy.robots.SimRobot`) is checked every tick: pressing harder than the safety
    config allows triggers the filter's emergency stop, and from then on every tick holds the pose the
    arm had when it stopped. Other robots skip the check.
    """

    def __init__(self, client: PolicyClient, safety: SafetyFilter, robot: RobotAdapter, fps: int = DEFAULT_FPS,
                 aggregation: str = "latest", request_when_remaining: int = DEFAULT_REQUEST_WHEN_REMAINING,
                 ema_alpha: float | None = None, on_tick: Callable[[Observation, Tick], None] | None = None):
        if request_when_remaining < 1:
            raise ValueError(f"request_when_remaining must be at least 1 (ask when fewer steps are planned), "
                             f"got {request_when_remaining}")
        self.client, self.safety, self.robot, self.fps = client, safety, robot, fps
        self.request_when_remaining, self.on_tick = request_when_remaining, on_tick
        self.aggregation = aggregation
        self.contact_force: Callable[[], float] | None = getattr(robot, "contact_force", None)
        self.smoother = EmaSmoother(ema_alpha) if ema_alpha is not None else None
        self.queue = ChunkQueue(aggregation)
        self._queue_lock = threading.Lock()  # the inference thread adds, the control loop pops
        self._step = 0
        self._trace = Trace(fps)

    def run(self, instruction: str, max_steps: int, until: Callable[[], bool] | None = None) -> Trace:
        """Tick ``max_steps`` times (or until ``until()`` is true); the trace of what happened.

        Raises :class:`ServerError` if the server refused a request; the arm keeps its last command.
        """
        self._trace, self.queue = Trace(self.fps), ChunkQueue(self.aggregation)  # steps count from 0 again
        if self.smoother is not None:
            self.smoother.reset()
        inference = InferenceThread(self.client, instruction, self._add_chunk, self._say)
        try:
            self._tick_until_done(inference, max_steps, until)
        finally:
            inference.close()
        return self._trace

    def _tick_until_done(self, inference: InferenceThread, max_steps: int, until: Callable[[], bool] | None) -> None:
        clock, period = self.robot.clock, 1.0 / self.fps
        start = deadline = clock.now()
        hold_command = self.robot.observe()[1]  # latched once: re-reading it every tick would let the arm sag
        for step in range(max_steps):
            clock.sleep_until(deadline)
            self._step = step
            tick, observation = self._tick(inference, step, clock.now() - start, hold_command)
            hold_command = tick.action
            self._trace.ticks.append(tick)
            if self.on_tick is not None:
                self.on_tick(observation, tick)
            raise_if_failed(inference)
            if until is not None and until():
                return
            deadline = max(deadline + period, clock.now())  # late: start the next tick now, never in a burst

    def _tick(self, inference: InferenceThread, step: int, now: float,
              hold_command: np.ndarray) -> tuple[Tick, Observation]:
        """One tick at ``now`` (seconds since the start of the run): observe, maybe request, command."""
        observation, joints = self.robot.observe()
        contact = self._check_contact(now)
        with self._queue_lock:
            planned = self.queue.remaining(step)
            fresh = self.queue.pop(step)
        if planned < self.request_when_remaining and inference.offer(observation, step):
            self._trace.requests += 1
        if self.safety.emergency_stopped:  # the filter holds the pose of the stop, whatever it is given
            safe = self.safety.filter(hold_command, joints, now)
            command, interventions = safe.action, safe.interventions
        elif fresh is None:  # (on a tick with a fresh action, filter() itself restarts the watchdog's clock)
            watchdog = self.safety.watchdog(now)
            command = hold_command if watchdog is None else watchdog.action
            interventions = [] if watchdog is None else watchdog.interventions
        else:
            if self.smoother is not None:
                fresh = self.smoother.smooth(fresh)
            safe = self.safety.filter(fresh, joints, now)
            command, interventions = safe.action, safe.interventions
        self.robot.command(command)
        return Tick(now, step, command, fresh is None, planned, contact + tuple(i.kind for i in interventions),
                    inference.server_down), observation

    def _check_contact(self, now: float) -> tuple[str, ...]:
        """``("contact",)`` if the arm presses too hard and the e-stop triggers at this tick, else ``()``.

        Only checked until the e-stop is on: one crash is one contact, however long the arm keeps touching.
        """
        if self.contact_force is None or self.safety.emergency_stopped:
            return ()
        return ("contact",) if self.safety.check_contact(self.contact_force(), now) else ()

    def _add_chunk(self, result: InferResult, observation_step: int) -> None:
        """Called on the inference thread: the chunk answers the observation of ``observation_step``."""
        with self._queue_lock:
            self.queue.add(result.chunk, observation_step)
        self._trace.arrivals.append(ChunkArrival(observation_step, self._step, result.compute_ms,
                                                 result.round_trip_ms))

    def _say(self, message: str) -> None:
        logger.warning(message)
        self._trace.messages.append(message)


# ── One episode ─────────────────────────────────────────────────────────────────────────────


def run_episode(client: PolicyClient, robot: RobotAdapter, instruction: str, seconds: float = 10.0,
                fps: int = DEFAULT_FPS, safety: SafetyFilter | None = None, aggregation: str = "latest",
                request_when_remaining: int = DEFAULT_REQUEST_WHEN_REMAINING, ema_alpha: float | None = None,
                stop_on_success: bool = True,
                on_tick: Callable[[Observation, Tick], None] | None = None) -> EpisodeResult:
    """Run one episode of ``seconds`` (less if the task succeeds first) and summarise it.

    ``safety``: a fresh ``SafetyFilter()`` if not given. Give each episode its own: a filter remembers
    the last command, and the next episode's first step would be limited relative to it.
    The other options are :class:`ControlLoop`'s.
    """
    safety = safety if safety is not None else SafetyFilter()
    loop = ControlLoop(client, safety, robot, fps=fps, aggregation=aggregation,
                       request_when_remaining=request_when_remaining, ema_alpha=ema_alpha, on_tick=on_tick)
    until = robot.success if stop_on_success else None
    trace = loop.run(instruction, max_steps=round(seconds * fps), until=until)
    return summarize(trace, robot.success())
