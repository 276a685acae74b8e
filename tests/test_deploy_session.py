"""The deployment session helpers: the server as a child process, its failures, and the misbehaving policies.

Most tests start the dummy policy's server, which needs no model and answers within a fraction of a
second; one starts the ACT server on a folder without a checkpoint, which takes the seconds LeRobot
needs to import (about 9 on a 2-core machine). No test asserts a duration.
"""

from __future__ import annotations

import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from course_lib.deploy.client import PolicyClient, ServerUnavailable
from course_lib.deploy.fakes import OUT_OF_RANGE_VALUE, DirectClient, FaultyPolicy, SlowPolicy
from course_lib.deploy.policies import DummyPolicy
from course_lib.deploy.robot_client import run_episode
from course_lib.deploy.robots import SimRobot
from course_lib.deploy.server_process import ServerFailed, default_socket_path, start_server_process
from course_lib.deploy.session import crash_and_restart, serving_in_process
from course_lib.deploy.trace import timing_summary
from course_lib.sim import task_for

INSTRUCTION = task_for("red")
OBSERVATION = {"state": np.zeros(6, dtype=np.float32), "front": np.zeros((96, 128, 3), dtype=np.uint8)}


@pytest.fixture
def socket_path() -> Iterator[Path]:
    """A short path: pytest's ``tmp_path`` can exceed the 107 bytes a socket path may have."""
    with tempfile.TemporaryDirectory(prefix="deploy-session-") as folder:
        yield Path(folder) / "policy.sock"


def test_a_server_process_answers_health_dies_when_killed_and_starts_again(socket_path, tmp_path):
    server = start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path)
    try:
        health = server.health()
        assert health["status"] == "ok" and health["policy"] == "dummy"
        assert "serving the dummy policy" in server.log_tail()
        assert server.log_path.parent == tmp_path
    finally:
        server.kill()
    assert not server.alive
    with pytest.raises(ServerUnavailable):
        PolicyClient(socket_path=socket_path).health()
    with server.respawn() as again:  # on the socket file the killed one left behind
        assert again.health()["status"] == "ok" and again.pid != server.pid
        assert again.log_path != server.log_path
    assert not again.alive and not socket_path.exists()  # stop() is Ctrl-C: the server removed its socket


def test_the_default_socket_folder_is_private_and_goes_with_the_server(tmp_path):
    socket_path = default_socket_path()
    assert socket_path.parent.stat().st_mode & 0o777 == 0o700
    with start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path) as server:
        assert server.health()["status"] == "ok"
    assert not socket_path.parent.exists()


def test_a_server_started_from_a_background_job_still_stops_cleanly_on_ctrl_c(socket_path, tmp_path):
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # what `make test &` in a script hands its children
    try:
        server = start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)
    with server:
        assert server.health()["status"] == "ok"
    assert server.process.returncode == 0 and not socket_path.exists()  # it heard the Ctrl-C, was not killed


def test_a_missing_policy_path_is_named_before_any_process_starts(socket_path, tmp_path):
    missing = tmp_path / "no_such_run"
    with pytest.raises(FileNotFoundError, match=f"no policy at {missing}"):
        start_server_process("act", missing, socket_path, log_dir=tmp_path)
    assert not list(tmp_path.glob("*.log"))


def test_a_folder_without_a_checkpoint_fails_with_the_servers_own_words(socket_path, tmp_path):
    empty_run = tmp_path / "empty_run"
    empty_run.mkdir()
    with pytest.raises(ServerFailed) as failure:
        start_server_process("act", empty_run, socket_path, log_dir=tmp_path)
    message = str(failure.value)
    assert "exited with status 2" in message
    assert f"No trained policy under {empty_run}" in message  # the tail of the server's log


def test_a_second_server_on_the_same_socket_is_refused_not_mistaken_for_the_first(socket_path, tmp_path):
    with start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path) as first:
        time.sleep(1.5)  # the check tells the servers apart by how long each has been up
        with pytest.raises(ServerFailed, match="another policy server already answers"):
            start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path)
        assert first.health()["status"] == "ok"


def test_a_server_that_cannot_listen_is_reported_with_its_log(tmp_path):
    with pytest.raises(ServerFailed, match="No such file or directory"):
        start_server_process("dummy", socket_path=tmp_path / "missing" / "policy.sock", log_dir=tmp_path)


def test_the_token_travels_in_the_environment_not_the_command_line(tmp_path):
    server = start_server_process("dummy", tcp="127.0.0.1:0", token="s3cret", log_dir=tmp_path, wait=False)
    try:
        assert "s3cret" not in server.command_line and "--token" not in server.command
    finally:
        server.kill()


def test_a_slowed_or_faulty_act_runs_through_the_session_module(socket_path, tmp_path):
    policy_path = tmp_path  # exists; the command is only built and checked here, not served
    slow = start_server_process("act", policy_path, socket_path, min_compute_s=0.1, log_dir=tmp_path, wait=False)
    slow.kill()
    assert slow.command[1:3] == ["-m", "course_lib.deploy.session"] and "--min-compute-s" in slow.command
    dummy = start_server_process("dummy", socket_path=socket_path, min_compute_s=0.1, log_dir=tmp_path, wait=False)
    dummy.kill()
    assert dummy.command[1:3] == ["-m", "course_lib.deploy.server"] and "--delay-s" in dummy.command


@pytest.mark.parametrize("fault", ["nan", "out_of_range", "too_fast"])
def test_every_third_chunk_carries_the_fault(fault):
    policy = FaultyPolicy(DummyPolicy(), fault, every=3, joint="elbow_flex")
    chunks = [policy.predict_chunk(OBSERVATION, INSTRUCTION) for _ in range(6)]
    clean = DummyPolicy().predict_chunk(OBSERVATION, INSTRUCTION)
    for index, chunk in enumerate(chunks, start=1):
        if index % 3:
            assert np.array_equal(chunk, clean)
        else:
            assert np.array_equal(np.delete(chunk, 2, axis=1), np.delete(clean, 2, axis=1))  # only elbow_flex
    faulty = chunks[2][:, 2]
    if fault == "nan":
        assert np.all(np.isnan(faulty))
    elif fault == "out_of_range":
        assert np.all(faulty == OUT_OF_RANGE_VALUE)
    else:
        assert np.all(np.abs(np.diff(faulty)) > 50)  # 80 degrees back and forth
    assert policy.faulty_chunks == 2


def test_a_slow_policy_takes_at_least_its_minimum():
    policy = SlowPolicy(DummyPolicy(), min_compute_s=0.05)
    start = time.perf_counter()
    policy.predict_chunk(OBSERVATION, INSTRUCTION)
    assert time.perf_counter() - start >= 0.05
    assert policy.features == DummyPolicy().features and policy.chunk_size == 10


def test_nan_from_a_direct_client_is_caught_by_the_robots_filter():
    robot = SimRobot(seed=0, real_time=False)
    try:
        result = run_episode(DirectClient(FaultyPolicy(DummyPolicy(), "nan", every=1)), robot, INSTRUCTION,
                             seconds=0.5, stop_on_success=False)
    finally:
        robot.close()
    assert result.interventions["nan"] > 0
    assert np.all(np.isfinite([tick.action for tick in result.trace.ticks]))


def test_an_in_process_server_keeps_its_errors_out_of_the_notebook(tmp_path, capsys):
    from course_lib.deploy.client import ServerError

    with serving_in_process(FaultyPolicy(DummyPolicy(), "nan", every=1), log_dir=tmp_path) as client:
        with pytest.raises(ServerError, match="non-finite"):
            client.infer(OBSERVATION, INSTRUCTION)
    assert "non-finite" in (tmp_path / "policy_server_in_process.log").read_text()
    assert "Traceback" not in capsys.readouterr().err


def test_a_crashed_server_is_restarted_and_the_episode_resumes(socket_path, tmp_path):
    server = start_server_process("dummy", socket_path=socket_path, log_dir=tmp_path)
    robot = SimRobot(seed=0, real_time=True)
    try:
        with server.client(timeout_s=5.0) as client:
            result, replacement = crash_and_restart(server, client, robot, INSTRUCTION, crash_after_s=0.5,
                                                    resume_for_s=0.5, max_s=30.0)
    finally:
        robot.close()
        server.kill()
    try:
        assert not server.alive and replacement.alive
        assert result.server_down_ticks > 0 and result.holds > 0
        assert "answers again" in result.trace.messages[-1]
        after = [tick for tick in result.trace.ticks if tick.step > max(t.step for t in result.trace.ticks
                                                                          if t.server_down)]
        assert sum(not tick.hold for tick in after) >= 15
        summary = timing_summary(result)
        assert summary["policy_inference_hz"] > 0 and np.isfinite(summary["tick_period_ms_p99"])
    finally:
        replacement.stop()
