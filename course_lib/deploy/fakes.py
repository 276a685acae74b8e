"""Policies and a client that misbehave on purpose: for demonstrations and tests, never on a real arm.

Why a module of its own, and why in the library rather than in ``tests/``: notebook 06 uses them to show
what the safety filter is for, and ``python -m course_lib.deploy.session`` serves a policy through them in
a separate process; nothing else in the library needs them, and a robot-side program should not.

* :class:`SlowPolicy` pads every chunk to at least ``min_compute_s``: a bigger model on the same machine.
* :class:`FaultyPolicy` injects one of ``FAULTS`` into every ``every``-th chunk: NaN, out of range, too
  fast, a stall.
* :class:`DirectClient` calls a policy in this process with no server, and so without the server's own
  refusal of NaN: what the robot-side filter must then catch on its own.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from course_lib.deploy.client import InferResult
from course_lib.deploy.policies import ChunkPolicy

FAULTS = ("nan", "out_of_range", "too_fast", "stall")
STALL_S = 0.6
"""A stalled chunk's extra wait: three times the safety filter's watchdog timeout (0.2 s)."""
OUT_OF_RANGE_VALUE = 500.0
"""Far beyond every joint's range (``course_lib.sim.units.JOINT_LIMITS``: none reaches 200)."""
TOO_FAST_STEP = 40.0
"""Degrees back and forth between consecutive actions: five times what one tick may move (8)."""


class SlowPolicy:
    """``policy``, but every chunk takes at least ``min_compute_s``: a bigger model on the same machine.

    It pads with a sleep, so the imitation is the same on a fast and a slow computer: a smoke-scale
    ACT answers in a few milliseconds, much faster than a real model would.
    """

    def __init__(self, policy: ChunkPolicy, min_compute_s: float):
        if min_compute_s < 0:
            raise ValueError(f"min_compute_s must not be negative, got {min_compute_s}")
        self.policy, self.min_compute_s = policy, min_compute_s
        self.features, self.chunk_size = policy.features, policy.chunk_size
        self.name = getattr(policy, "name", type(policy).__name__)

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        start = time.perf_counter()
        chunk = self.policy.predict_chunk(observation, instruction)
        time.sleep(max(0.0, self.min_compute_s - (time.perf_counter() - start)))
        return chunk


class FaultyPolicy:
    """``policy`` with one kind of fault injected into every ``every``-th chunk (the others pass unchanged).

    =================  ======================================================================================
    ``nan``            the whole chunk of ``joint`` is NaN (the server refuses it; :class:`DirectClient` not)
    ``out_of_range``   ``joint`` is commanded to 500, far beyond its range
    ``too_fast``       ``joint`` jumps 40 degrees back and forth between consecutive actions
    ``stall``          the chunk is right but arrives ``STALL_S`` (0.6 s) late, three watchdog timeouts
    =================  ======================================================================================
    """

    def __init__(self, policy: ChunkPolicy, fault: str, every: int = 3, joint: str = "elbow_flex"):
        from course_lib.sim.units import MOTOR_NAMES

        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; faults: {', '.join(FAULTS)}")
        if every < 1:
            raise ValueError(f"every must be at least 1 (1: every chunk is faulty), got {every}")
        if joint not in MOTOR_NAMES:
            raise ValueError(f"unknown joint {joint!r}; joints: {', '.join(MOTOR_NAMES)}")
        self.policy, self.fault, self.every = policy, fault, every
        self.joint = MOTOR_NAMES.index(joint)
        self.features, self.chunk_size = policy.features, policy.chunk_size
        self.name = f"{getattr(policy, 'name', type(policy).__name__)} with {fault} faults"
        self.calls = self.faulty_chunks = 0

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        self.calls += 1
        chunk = np.array(self.policy.predict_chunk(observation, instruction), dtype=np.float32)
        if self.calls % self.every:
            return chunk
        self.faulty_chunks += 1
        if self.fault == "nan":
            chunk[:, self.joint] = np.nan
        elif self.fault == "out_of_range":
            chunk[:, self.joint] = OUT_OF_RANGE_VALUE
        elif self.fault == "too_fast":
            chunk[:, self.joint] += TOO_FAST_STEP * (-1.0) ** np.arange(len(chunk))
        else:
            time.sleep(STALL_S)
        return chunk


def wrap_policy(policy: ChunkPolicy, min_compute_s: float = 0.0, fault: str | None = None,
                fault_every: int = 3) -> ChunkPolicy:
    """``policy`` slowed to ``min_compute_s`` per chunk and/or with ``fault`` injected (unchanged if neither)."""
    if fault is not None:
        policy = FaultyPolicy(policy, fault, every=fault_every)
    if min_compute_s > 0:
        policy = SlowPolicy(policy, min_compute_s)
    return policy


class DirectClient:
    """A :class:`~course_lib.deploy.client.PolicyClient` stand-in that calls ``policy`` in this process.

    No socket and none of the server's checks: whatever the policy returns, NaN included, reaches the
    control loop. Use it to see what the robot-side safety filter does when the server's own guard is
    missing (a bug, another server, a different transport), never to drive a real arm.
    """

    def __init__(self, policy: ChunkPolicy):
        self.policy = policy

    def infer(self, observation: dict[str, np.ndarray], instruction: str) -> InferResult:
        start = time.perf_counter()
        chunk = np.asarray(self.policy.predict_chunk(observation, instruction), dtype=np.float32)
        compute_ms = (time.perf_counter() - start) * 1000
        return InferResult(chunk, compute_ms, compute_ms)

    def features(self) -> dict[str, Any]:
        return self.policy.features

    def close(self) -> None:
        pass

    def __enter__(self) -> DirectClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        pass
