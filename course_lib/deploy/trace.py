"""What one run of the control loop records, tick by tick, and the numbers, tables and plot read from it.

Why a module of its own: the control loop (:mod:`course_lib.deploy.robot_client`) writes the records
(:class:`Tick`, :class:`ChunkArrival`, :class:`Trace`), and everything else here reads them after the run,
from the trace alone, with none of the loop's threads: :func:`summarize` (an :class:`EpisodeResult`),
:func:`timing_summary` (rates, latencies, jitter), :func:`intervention_table` (what the safety filter did,
per run) and :func:`plot_timeline`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from course_lib.deploy.safety import INTERVENTION_KINDS
from course_lib.sim.units import MOTOR_NAMES


@dataclass(frozen=True)
class Tick:
    """One control tick, as it happened."""

    time_s: float
    """The loop's clock at the start of the tick, from the start of the run."""
    step: int
    action: np.ndarray
    """The command sent (after smoothing and the safety filter)."""
    hold: bool
    """No fresh action this tick: the last command was sent again."""
    queue_length: int
    """Steps planned from this one on, before it was popped."""
    interventions: tuple[str, ...]
    """The kinds of safety intervention this tick (``"velocity"``, ``"watchdog"``…), one per intervention."""
    server_down: bool
    """The policy server was unreachable during this tick."""


@dataclass(frozen=True)
class ChunkArrival:
    """One answered request: which observation it answered and when the chunk arrived."""

    observation_step: int
    arrival_step: int
    compute_ms: float
    round_trip_ms: float


@dataclass
class Trace:
    """Everything one run of the loop did, tick by tick; :func:`plot_timeline` draws it."""

    fps: int
    ticks: list[Tick] = field(default_factory=list)
    arrivals: list[ChunkArrival] = field(default_factory=list)
    requests: int = 0
    messages: list[str] = field(default_factory=list)
    """What the loop told the person at the robot (server down, server back)."""


@dataclass
class EpisodeResult:
    """How a deployed episode went: outcome, rates, timing, and what the safety filter did."""

    success: bool | None
    ticks: int
    holds: int
    effective_control_hz: float
    """Ticks with a fresh (not held) action per second, from the first fresh action on: the ticks before
    it wait for the first chunk, which is start-up latency (``first_action_s``), not the control rate."""
    first_action_s: float
    """Seconds from the first tick to the first fresh action (``nan`` if none came)."""
    policy_inference_hz: float
    """Answered requests per second."""
    control_period_ms_p50: float
    control_period_ms_p99: float
    """Percentiles of the time between two ticks: ``1000 / fps`` when the loop keeps its deadlines."""
    interventions: dict[str, int]
    server_down_ticks: int
    trace: Trace

    def __str__(self) -> str:
        outcome = {True: "success", False: "failure", None: "outcome unknown"}[self.success]
        stepped_in = ", ".join(f"{n} {kind}" for kind, n in self.interventions.items() if n) or "none"
        return (f"{outcome}: {self.ticks} ticks, {self.holds} held ({self.server_down_ticks} with the server down); "
                f"first action after {1000 * self.first_action_s:.0f} ms, then control {self.effective_control_hz:.1f} Hz, inference {self.policy_inference_hz:.1f} Hz; "
                f"tick period p50 {self.control_period_ms_p50:.1f} ms, p99 {self.control_period_ms_p99:.1f} ms; "
                f"safety interventions: {stepped_in}")


def summarize(trace: Trace, success: bool | None) -> EpisodeResult:
    """The numbers of one run, from its trace alone."""
    ticks = trace.ticks
    seconds = (ticks[-1].time_s - ticks[0].time_s + 1.0 / trace.fps) if ticks else 0.0
    periods_ms = 1000 * np.diff([tick.time_s for tick in ticks]) if len(ticks) > 1 else np.full(1, np.nan)
    counts = Counter(kind for tick in ticks for kind in tick.interventions)
    holds = sum(tick.hold for tick in ticks)
    first_fresh = next((tick for tick in ticks if not tick.hold), None)
    steady_s = (ticks[-1].time_s - first_fresh.time_s + 1.0 / trace.fps) if first_fresh else 0.0
    return EpisodeResult(
        success=success, ticks=len(ticks), holds=holds,
        effective_control_hz=(len(ticks) - holds) / steady_s if steady_s else 0.0,
        first_action_s=first_fresh.time_s - ticks[0].time_s if first_fresh else float("nan"),
        policy_inference_hz=len(trace.arrivals) / seconds if seconds else 0.0,
        control_period_ms_p50=float(np.percentile(periods_ms, 50)),
        control_period_ms_p99=float(np.percentile(periods_ms, 99)),
        interventions={kind: counts[kind] for kind in INTERVENTION_KINDS},
        server_down_ticks=sum(tick.server_down for tick in ticks), trace=trace)


def plot_timeline(trace: Trace, joint: str = "shoulder_pan"):
    """Two panels over time: one joint's command with the held ticks marked, and the queue's length.

    Dashed lines mark chunk arrivals. Look for holds where the queue ran dry (inference too slow
    for ``request_when_remaining``) and for jumps in the command right after an arrival (chunks
    that disagree: try ``aggregation="ensemble"`` or ``ema_alpha``).
    """
    import matplotlib.pyplot as plt

    from course_lib.plots import show_once

    if joint not in MOTOR_NAMES:
        raise ValueError(f"unknown joint {joint!r}; joints: {', '.join(MOTOR_NAMES)}")
    times = np.array([tick.time_s for tick in trace.ticks])
    commands = np.array([tick.action[MOTOR_NAMES.index(joint)] for tick in trace.ticks])
    held = np.array([tick.hold for tick in trace.ticks], dtype=bool)
    fig, (action_ax, queue_ax) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    action_ax.plot(times, commands, label=f"{joint} command")
    action_ax.scatter(times[held], commands[held], color="tab:red", s=10, label="held", zorder=3)
    action_ax.set_ylabel("degrees" if joint != "gripper" else "0-100")
    queue_ax.step(times, [tick.queue_length for tick in trace.ticks], where="post", color="tab:green")
    queue_ax.set_ylabel("steps planned")
    queue_ax.set_xlabel("time (s)")
    tick_times = {tick.step: tick.time_s for tick in trace.ticks}
    arrival_times = [tick_times[a.arrival_step] for a in trace.arrivals if a.arrival_step in tick_times]
    for arrival_time in arrival_times:
        for ax in (action_ax, queue_ax):
            ax.axvline(arrival_time, color="gray", linestyle="--", linewidth=0.6)
    action_ax.plot([], [], color="gray", linestyle="--", linewidth=0.6, label="chunk arrives")
    action_ax.legend(fontsize="small", loc="best")
    return show_once(fig)


def timing_summary(result: EpisodeResult) -> dict[str, float]:
    """The rates, latencies and jitter of one :class:`EpisodeResult`.

    ``latency_ticks``: control ticks from the observation a chunk answers to its arrival, i.e. the
    chunk's first actions that were already in the past when it came. ``sync_max_hz``: the most a
    loop that waited for every answer could tick, 1000 / the median round trip.
    """
    trace = result.trace
    arrivals = trace.arrivals
    compute = np.array([a.compute_ms for a in arrivals]) if arrivals else np.full(1, np.nan)
    round_trip = np.array([a.round_trip_ms for a in arrivals]) if arrivals else np.full(1, np.nan)
    latency = np.array([a.arrival_step - a.observation_step for a in arrivals]) if arrivals else np.full(1, np.nan)
    times = np.array([tick.time_s for tick in trace.ticks])
    periods = 1000 * np.diff(times) if len(times) > 1 else np.full(1, np.nan)
    return {
        "effective_control_hz": result.effective_control_hz,
        "first_action_ms": 1000 * result.first_action_s,
        "policy_inference_hz": result.policy_inference_hz,
        "compute_ms_p50": float(np.percentile(compute, 50)),
        "compute_ms_p99": float(np.percentile(compute, 99)),
        "round_trip_ms_p50": float(np.percentile(round_trip, 50)),
        "round_trip_ms_p99": float(np.percentile(round_trip, 99)),
        "transport_ms_p50": float(np.percentile(round_trip - compute, 50)),
        "latency_ticks_p50": float(np.percentile(latency, 50)),
        "latency_ticks_max": float(np.max(latency)),
        "tick_period_ms_p50": float(np.percentile(periods, 50)),
        "tick_period_ms_p90": float(np.percentile(periods, 90)),
        "tick_period_ms_p99": float(np.percentile(periods, 99)),
        "tick_period_ms_max": float(np.max(periods)),
        "sync_max_hz": float(1000 / np.percentile(round_trip, 50)),
    }


def intervention_table(results: dict[str, EpisodeResult]) -> str:
    """One row per run (name -> ``EpisodeResult``): ticks, holds and each kind of safety intervention."""
    header = ["run", "ticks", "held", *INTERVENTION_KINDS]
    rows = [[name, str(r.ticks), str(r.holds), *(str(r.interventions[kind]) for kind in INTERVENTION_KINDS)]
            for name, r in results.items()]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(cell.rjust(w) if i else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths)))
             for row in [header, *rows]]
    return "\n".join(lines)
