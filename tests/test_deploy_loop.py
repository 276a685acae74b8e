"""The robot-side control loop: asynchronous chunks, server failures, injected faults, deployment logs, bench.

Timing on this machine is shared with other jobs, so no test asserts a duration: they assert counts
(ticks, answers, interventions) and ratios with wide margins. Runs that only need *some* latency
use ``SimRobot(real_time=False)``, which ticks as fast as the CPU allows in simulated time.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from course_lib.deploy.client import InferResult, PolicyClient, ServerError
from course_lib.deploy.episode_log import OUTCOMES_FILE, DeploymentLogger, episode_outcomes
from course_lib.deploy.policies import DummyPolicy
from course_lib.deploy.robot_client import run_episode
from course_lib.deploy.robots import LeRobotRobot, SimRobot
from course_lib.deploy.safety import SafetyConfig, SafetyFilter
from course_lib.deploy.server import PolicyServer
from course_lib.deploy.trace import Trace, plot_timeline
from course_lib.sim import task_for
from course_lib.sim.units import FEATURE_NAMES, LOWER_LIMITS, UPPER_LIMITS

INSTRUCTION = task_for("red")
MAX_STEP = np.array(SafetyConfig().max_step)


# ── Policies that misbehave ─────────────────────────────────────────────────────────────────


class OutOfRangePolicy(DummyPolicy):
    """Every joint far beyond its limit."""

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.full((self.chunk_size, 6), 500.0, dtype=np.float32)


class TooFastPolicy(DummyPolicy):
    """Targets that jump 40 units back and forth every step: five times what one tick may move."""

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        signs = (-1.0) ** np.arange(self.chunk_size)[:, None]
        return (observation["state"][None, :] + 40.0 * signs).astype(np.float32)


class NaNPolicy(DummyPolicy):
    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.full((self.chunk_size, 6), np.nan, dtype=np.float32)


class SpikyPolicy(DummyPolicy):
    """A normal policy whose ``spike_on``-th answer takes ``spike_s`` (a GC pause, a swapped-out model)."""

    def __init__(self, spike_on: int, spike_s: float):
        super().__init__(chunk_size=10)
        self.spike_on, self.spike_s, self.calls = spike_on, spike_s, 0

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        self.calls += 1
        if self.calls == self.spike_on:
            time.sleep(self.spike_s)
        return super().predict_chunk(observation, instruction)


class IntoTheTablePolicy(DummyPolicy):
    """Every action the pose that puts the jaws 2 cm into the table (as in test_deploy_safety.py)."""

    UNDER_TABLE = np.array([0.0, 7.5, 31.5, 51.0, 0.0, 30.0])

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.tile(self.UNDER_TABLE, (self.chunk_size, 1)).astype(np.float32)


class NaNClient:
    """A client whose server lacks its own NaN check: the robot-side filter is the only guard left."""

    def infer(self, observation: dict[str, np.ndarray], instruction: str) -> InferResult:
        return InferResult(np.full((10, 6), np.nan, dtype=np.float32), compute_ms=0.0, round_trip_ms=0.0)


# ── Helpers ─────────────────────────────────────────────────────────────────────────────────


@pytest.fixture
def socket_path() -> Iterator[Path]:
    """A short path: pytest's ``tmp_path`` can exceed the 107 bytes a socket path may have."""
    with tempfile.TemporaryDirectory(prefix="deploy-loop-") as folder:
        yield Path(folder) / "policy.sock"


@contextmanager
def serving(policy: DummyPolicy, socket_path: Path) -> Iterator[PolicyClient]:
    with PolicyServer(policy, socket_path=socket_path).start(), \
            PolicyClient(socket_path=socket_path, timeout_s=5.0) as client:
        yield client


@contextmanager
def sim_robot(real_time: bool) -> Iterator[SimRobot]:
    robot = SimRobot(seed=0, cube_color="red", real_time=real_time)
    try:
        yield robot
    finally:
        robot.close()


def fresh(trace: Trace) -> list:
    return [tick for tick in trace.ticks if not tick.hold]


def commands(ticks: list) -> np.ndarray:
    return np.array([tick.action for tick in ticks])


# ── Rates ───────────────────────────────────────────────────────────────────────────────────


def test_control_runs_faster_than_a_policy_slower_than_30_hz(socket_path):
    policy = DummyPolicy(chunk_size=30, delay_s=0.2)  # 5 chunks per second at most: 6x slower than the ticks
    with serving(policy, socket_path) as client, sim_robot(real_time=True) as robot:
        result = run_episode(client, robot, INSTRUCTION, seconds=2.0, stop_on_success=False,
                             request_when_remaining=30)
    answers, fresh_ticks = len(result.trace.arrivals), result.ticks - result.holds
    assert answers >= 3 and result.server_down_ticks == 0
    # 30 Hz against at most 5: about 6 in an unloaded run, and above 2 while the loop keeps at least 10 Hz
    # (a busy 2-core machine slows the ticks, never the sleep that stands in for the model)
    assert fresh_ticks > 2 * answers
    assert result.effective_control_hz > 2 * result.policy_inference_hz
    assert all(arrival.observation_step < arrival.arrival_step for arrival in result.trace.arrivals)
    figure = plot_timeline(result.trace, joint="gripper")
    assert len(figure.axes) == 2


# ── Server failures ─────────────────────────────────────────────────────────────────────────


def test_killing_the_server_holds_the_arm_and_a_new_server_resumes_it(socket_path):
    servers = [PolicyServer(DummyPolicy(), socket_path=socket_path).start()]

    def kill_then_restart(observation, tick) -> None:
        if tick.step == 15:
            servers[-1].close()
        if tick.step == 45:
            servers.append(PolicyServer(DummyPolicy(), socket_path=socket_path).start())

    try:
        with PolicyClient(socket_path=socket_path, timeout_s=5.0) as client, sim_robot(real_time=True) as robot:
            result = run_episode(client, robot, INSTRUCTION, seconds=3.5, stop_on_success=False,
                                 on_tick=kill_then_restart)
    finally:
        servers[-1].close()
    ticks = result.trace.ticks
    down = [tick for tick in ticks if tick.server_down]
    held_while_down = [tick for tick in down if tick.hold]
    assert len(down) >= 10 and result.server_down_ticks == len(down)
    assert len(held_while_down) >= 10
    held = commands(held_while_down)
    assert np.all(np.isfinite(held)) and np.all(held == held[0])  # one pose, kept
    assert np.all(held >= LOWER_LIMITS) and np.all(held <= UPPER_LIMITS)
    messages = result.trace.messages
    assert sum("cannot reach the policy server" in message for message in messages) == 1, messages
    assert "then holds still" in messages[0] and "answers again" in messages[-1]
    resumed = [tick for tick in ticks if tick.step > down[-1].step and not tick.hold]
    assert len(resumed) >= 10


def test_a_refused_request_stops_the_loop_with_the_servers_reason(socket_path):
    policy = DummyPolicy(image_shape=(48, 64, 3))  # trained on smaller frames than the robot sends
    with serving(policy, socket_path) as client, sim_robot(real_time=False) as robot:
        with pytest.raises(ServerError, match=r"'front' has shape \(96, 128, 3\).*control loop stopped"):
            run_episode(client, robot, INSTRUCTION, seconds=2.0)


def test_a_policy_that_returns_nan_is_refused_by_the_server_and_stops_the_loop(socket_path):
    sent = []
    with serving(NaNPolicy(), socket_path) as client, sim_robot(real_time=False) as robot:
        with pytest.raises(ServerError, match="non-finite"):
            run_episode(client, robot, INSTRUCTION, seconds=2.0, on_tick=lambda obs, tick: sent.append(tick))
    assert sent and np.all(np.isfinite(commands(sent)))


# ── Injected faults ─────────────────────────────────────────────────────────────────────────


def test_nan_actions_that_reach_the_robot_are_all_held_and_counted():
    safety = SafetyFilter()
    with sim_robot(real_time=False) as robot:
        start = robot.sim.joint_positions()
        result = run_episode(NaNClient(), robot, INSTRUCTION, seconds=1.0, safety=safety, stop_on_success=False)
    executed = fresh(result.trace)
    assert len(executed) >= 10
    assert all("nan" in tick.interventions for tick in executed)
    assert safety.counts["nan"] == result.interventions["nan"] == len(executed)
    held = commands(executed)
    assert np.all(held == held[0])  # the pose the filter found at its first action, kept
    assert np.allclose(held, start, atol=0.5)  # where the arm started, give or take its sag in one tick


@pytest.mark.parametrize("policy, expected_kind", [(OutOfRangePolicy(), "joint_limit"), (TooFastPolicy(), "velocity")])
def test_out_of_range_and_too_fast_actions_are_all_clipped_or_held_and_counted(socket_path, policy, expected_kind):
    safety = SafetyFilter()
    with serving(policy, socket_path) as client, sim_robot(real_time=False) as robot:
        result = run_episode(client, robot, INSTRUCTION, seconds=1.0, safety=safety, stop_on_success=False)
    executed = fresh(result.trace)
    assert len(executed) >= 10
    assert all(tick.interventions for tick in executed)  # 100 %: none went through untouched
    assert result.interventions[expected_kind] > 0
    assert result.interventions == safety.counts
    sent = commands(result.trace.ticks)
    assert np.all(sent >= LOWER_LIMITS) and np.all(sent <= UPPER_LIMITS)
    # From the filter's first action on (its first step starts from the measured joints, not the held pose).
    from_first = commands(result.trace.ticks[executed[0].step:])
    assert np.all(np.abs(np.diff(from_first, axis=0)) <= MAX_STEP + 1e-9)


def test_a_latency_spike_longer_than_the_watchdog_holds_and_counts(socket_path):
    safety = SafetyFilter()  # watchdog after 0.2 s without a fresh action
    with serving(SpikyPolicy(spike_on=4, spike_s=0.8), socket_path) as client, sim_robot(real_time=True) as robot:
        result = run_episode(client, robot, INSTRUCTION, seconds=2.5, safety=safety, stop_on_success=False)
    watched = [tick for tick in result.trace.ticks if "watchdog" in tick.interventions]
    assert watched and all(tick.hold for tick in watched)
    assert result.interventions["watchdog"] == safety.counts["watchdog"] == len(watched)
    assert result.server_down_ticks == 0  # slow is not down: the client's timeout is 5 s
    assert any(not tick.hold for tick in result.trace.ticks if tick.step > watched[-1].step)


def test_pressing_into_the_table_triggers_the_contact_estop_and_the_arm_holds(socket_path):
    no_workspace = SafetyConfig(min_grasp_height_m=-math.inf, keep_out_boxes=())  # contact is the last guard left
    safety = SafetyFilter(no_workspace)
    with serving(IntoTheTablePolicy(), socket_path) as client, sim_robot(real_time=False) as robot:
        result = run_episode(client, robot, INSTRUCTION, seconds=3.0, safety=safety, stop_on_success=False)
        pressing_after = robot.contact_force()
    ticks = result.trace.ticks
    stop = next(index for index, tick in enumerate(ticks) if "contact" in tick.interventions)
    assert result.interventions["contact"] == safety.counts["contact"] == 1 and safety.emergency_stopped
    after = ticks[stop:]
    assert len(after) >= 10 and all("estop" in tick.interventions for tick in after)
    held = commands(after)
    assert np.all(held == held[0])  # the pose measured at the stop, kept
    assert pressing_after < no_workspace.max_contact_force_n  # holding the measured pose releases the push


# ── A real robot's adapter ──────────────────────────────────────────────────────────────────


class FakeLeRobotRobot:
    """The two calls of a LeRobot ``Robot`` the adapter uses; the joints follow the last command."""

    action_features = {name: float for name in FEATURE_NAMES}

    def __init__(self) -> None:
        self.joints = {name: 0.0 for name in FEATURE_NAMES}
        self.sent: list[dict[str, float]] = []

    def get_observation(self) -> dict:
        return {**self.joints, "front": np.zeros((96, 128, 3), dtype=np.uint8)}

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        self.sent.append(action)
        self.joints = dict(action)
        return action


def test_a_lerobot_robot_is_driven_through_its_own_calls(socket_path):
    fake = FakeLeRobotRobot()
    with serving(DummyPolicy(), socket_path) as client:
        result = run_episode(client, LeRobotRobot(fake), INSTRUCTION, seconds=0.5)
    assert result.success is None  # a real arm cannot tell
    assert len(fake.sent) == result.ticks and set(fake.sent[-1]) == set(FEATURE_NAMES)
    assert result.ticks > result.holds  # the dummy's ramp reached the arm
    with pytest.raises(ValueError, match="no camera 'wrist'"):
        LeRobotRobot(fake, camera="wrist").observe()


# ── Deployment logging ──────────────────────────────────────────────────────────────────────


def test_the_deployment_log_is_a_dataset_whose_flags_match_the_filter(socket_path, tmp_path):
    log = DeploymentLogger(tmp_path / "deployments", task=INSTRUCTION)
    results, counts = [], Counter()
    for policy, success in ((DummyPolicy(), True), (OutOfRangePolicy(), False)):
        safety = SafetyFilter()
        with serving(policy, socket_path) as client, sim_robot(real_time=False) as robot:
            results.append(run_episode(client, robot, INSTRUCTION, seconds=0.7, safety=safety,
                                       stop_on_success=False, on_tick=log.on_tick))
        log.end_episode(success)
        counts.update(safety.counts)
    log.close()

    from course_lib.datasets import load_local_dataset

    dataset = load_local_dataset(tmp_path / "deployments")
    frames = dataset.hf_dataset.with_format("numpy")
    ticks = [tick for result in results for tick in result.trace.ticks]
    assert dataset.num_episodes == 2 and dataset.num_frames == len(ticks)
    per_kind = np.stack(frames["deploy.interventions"]).sum(axis=0)
    assert dict(zip(dataset.features["deploy.interventions"]["names"], per_kind.tolist())) == dict(counts)
    assert np.sum(frames["deploy.intervened"]) == sum(bool(tick.interventions) for tick in ticks) > 0
    assert np.sum(frames["deploy.hold"]) == sum(tick.hold for tick in ticks)
    assert np.allclose(np.stack(frames["action"]), commands(ticks))
    assert [outcome["success"] for outcome in episode_outcomes(tmp_path / "deployments")] == [True, False]
    assert dataset[0]["observation.images.front"].shape == (3, 96, 128)


def test_an_outcome_whose_episode_was_never_saved_is_dropped_on_reopen(tmp_path):
    root = tmp_path / "deployments"
    log = DeploymentLogger(root, task=INSTRUCTION)
    observation = {"state": np.zeros(6, dtype=np.float32), "front": np.zeros((96, 128, 3), dtype=np.uint8)}
    for _ in range(3):
        log.log(observation, np.zeros(6), ["velocity"])
    log.end_episode(success=True)
    log.close()
    stale = episode_outcomes(root) + [{"episode_index": 1, "success": True, "frames": 3}]  # killed mid-save
    (root / OUTCOMES_FILE).write_text(json.dumps(stale))
    reopened = DeploymentLogger(root, task=INSTRUCTION)
    reopened.log(observation, np.zeros(6), [])
    reopened.end_episode(success=False)
    reopened.close()
    assert [(o["episode_index"], o["success"]) for o in episode_outcomes(root)] == [(0, True), (1, False)]
    with pytest.raises(ValueError, match="unknown intervention kinds"):
        DeploymentLogger(root, task=INSTRUCTION).log(observation, np.zeros(6), ["speeding"])


# ── The benchmark ───────────────────────────────────────────────────────────────────────────


def test_the_deploy_benchmark_prints_every_number(capsys):
    from course_lib.bench import deploy

    assert deploy.main(["--requests", "50", "--seconds", "2"]) == 0
    printed = dict(line.split("=", 1) for line in capsys.readouterr().out.splitlines() if "=" in line)
    required = ["server_overhead_ms_p50", "server_overhead_ms_p99", "effective_control_hz", "policy_inference_hz",
                "control_period_ms_p50", "control_period_ms_p99", "lerobot_async_overhead_ms_p50",
                "overload_clients", "overload_tries", "overload_answered_fraction", "overload_p99_ms",
                "overload_single_p99_ms", "overload_after_load_ms", "overload_server_threads_peak"]
    assert all(name in printed for name in required), printed
    assert np.isfinite(float(printed["lerobot_async_overhead_ms_p50"])), printed.get("lerobot_async_error")
    assert float(printed["effective_control_hz"]) > float(printed["policy_inference_hz"])
