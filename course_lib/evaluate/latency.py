"""Is a policy fast enough to drive the arm at its control rate?

The SO-100 is commanded 30 times a second: every control step has 1/30 s ≈ 33.3 ms for the policy to
answer. A chunking policy (ACT predicts ``chunk_size`` actions, runs ``n_action_steps`` of them) is
fast on most steps, when it only pops the next action of its queue, and slow on the step where it
predicts a new chunk. Its *average* rate can look comfortable while that one step misses the deadline
and the arm stalls for a tick. So :func:`measure_latency` times every ``act`` call over many control
steps (several chunks' worth) and :meth:`LatencyReport.meets` asks whether the *worst* step fits.

Run synchronously, as here and in the simulator, a slow step makes the arm wait. Notebook 06 shows the
other answer: compute the next chunk in a thread while the current one runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

DEFAULT_CONTROL_HZ = 30.0
"""The rate LeRobot drives the SO-100 at (``fps`` of the course's datasets)."""


@dataclass(frozen=True, eq=False)
class LatencyReport:
    """How long each ``act`` call (one control step) took, in milliseconds."""

    per_call_ms: np.ndarray
    batch_size: int = 1
    """Episodes answered by each call (one action each)."""

    @property
    def p50_ms(self) -> float:
        return float(np.percentile(self.per_call_ms, 50))

    @property
    def p99_ms(self) -> float:
        return float(np.percentile(self.per_call_ms, 99))

    @property
    def worst_ms(self) -> float:
        """The slowest call: for a chunking policy, a step on which it predicted a new chunk."""
        return float(np.max(self.per_call_ms))

    @property
    def mean_ms(self) -> float:
        return float(np.mean(self.per_call_ms))

    @property
    def calls_per_s(self) -> float:
        """Control steps per second the policy sustains on average (chunk predictions amortised)."""
        return 1000.0 / max(self.mean_ms, 1e-9)

    @property
    def actions_per_s(self) -> float:
        """Actions per second over the batch: ``calls_per_s`` times the episodes each call answers."""
        return self.calls_per_s * self.batch_size

    def meets(self, control_hz: float = DEFAULT_CONTROL_HZ) -> bool:
        """Whether even the slowest step fits in one control period (``1/control_hz`` seconds)."""
        if control_hz <= 0:
            raise ValueError(f"control_hz must be positive, got {control_hz}")
        return self.worst_ms <= 1000.0 / control_hz

    def __str__(self) -> str:
        budget = 1000.0 / DEFAULT_CONTROL_HZ
        verdict = "fits" if self.meets() else "misses"
        return (f"{len(self.per_call_ms)} steps: p50 {self.p50_ms:.2f} ms, p99 {self.p99_ms:.2f} ms, "
                f"worst {self.worst_ms:.2f} ms per step; {self.calls_per_s:,.0f} steps/s on average "
                f"({self.actions_per_s:,.0f} actions/s over a batch of {self.batch_size}); the worst step {verdict} "
                f"the {budget:.1f} ms of {DEFAULT_CONTROL_HZ:g} Hz")


def measure_latency(policy, observations: dict[str, np.ndarray], task: str, n_calls: int = 50,
                    warmup: int = 5) -> LatencyReport:
    """Time ``n_calls`` consecutive ``policy.act`` calls on ``observations`` after ``warmup`` untimed ones.

    ``policy`` is a :class:`~course_lib.rollout.BatchPolicy`; ``observations`` one batch of them
    (:func:`sim_observations` makes a real one). It is reset once, before the warm-up, so the timed
    calls run on as in an episode: choose ``n_calls`` to span several chunks (ACT at workshop scale
    predicts a chunk every 30 steps).
    """
    if n_calls < 1 or warmup < 0:
        raise ValueError(f"need n_calls >= 1 and warmup >= 0, got {n_calls} and {warmup}")
    batch = len(observations["state"])
    tasks, active = [task] * batch, np.ones(batch, dtype=bool)
    policy.reset(batch)
    for _ in range(warmup):  # first calls pay for lazy set-up (allocations, caches) that a real run pays once
        policy.act(observations, tasks, active)
    per_call = np.empty(n_calls)
    for i in range(n_calls):
        start = time.perf_counter()
        policy.act(observations, tasks, active)
        per_call[i] = (time.perf_counter() - start) * 1000.0
    return LatencyReport(per_call_ms=per_call, batch_size=batch)


def sim_observations(image_size: tuple[int, int] = (96, 128), cameras: tuple[str, ...] = ("front",),
                     seed: int = 0) -> dict[str, np.ndarray]:
    """One real observation batch from the simulator, shaped as the rollout loop passes it to a policy:
    ``{camera: (1, H, W, 3) uint8, ..., "state": (1, 6) float32}``."""
    from course_lib.rollout import stack_observations
    from course_lib.sim import SO100PickPlaceEnv

    env = SO100PickPlaceEnv(cameras=tuple(cameras), image_size=tuple(image_size))
    try:
        observation, _ = env.reset(seed=seed)
    finally:
        env.close()
    return stack_observations([observation], tuple(cameras))


def plot_latency(reports: dict[str, LatencyReport], control_hz: float = DEFAULT_CONTROL_HZ):
    """Every step's time per policy (dots), its p50, p99 and worst, against the control period (dashed)."""
    import matplotlib.pyplot as plt

    if not reports:
        raise ValueError("nothing to plot: pass at least one {name: LatencyReport}")
    budget = 1000.0 / control_hz
    fig, ax = plt.subplots(figsize=(8.5, 1.2 + 0.7 * len(reports)))
    rng = np.random.default_rng(0)
    floor = 1e-3  # ms: a log axis cannot show 0
    for row, (name, report) in enumerate(reports.items()):
        times = np.maximum(report.per_call_ms, floor)
        ax.scatter(times, row + rng.uniform(-0.15, 0.15, len(times)), s=8, alpha=0.35, color="tab:blue")
        for value, marker, label in ((report.p50_ms, "|", "p50"), (report.p99_ms, "d", "p99"),
                                     (report.worst_ms, "x", "worst")):
            ax.scatter([max(value, floor)], [row], marker=marker, s=120, color="black" if label != "worst" else
                       ("tab:green" if report.meets(control_hz) else "tab:red"), zorder=3,
                       label=label if row == 0 else None)
    ax.axvline(budget, color="tab:red", ls="--", label=f"{budget:.1f} ms = one step at {control_hz:g} Hz")
    ax.set_xscale("log")
    ax.set_yticks(range(len(reports)), list(reports))
    ax.set_ylim(len(reports) - 0.5, -0.5)
    ax.set_xlabel("time of one act() call = one control step, ms (log scale)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
    fig.tight_layout()
    plt.close(fig)  # shown once, as the cell's value
    return fig
