"""A video encoder may make the recording thread real-time; the course puts it back before starting processes."""

import os

import pytest

from course_lib.scheduling import normal_priority

needs_realtime = pytest.mark.skipif(
    not hasattr(os, "sched_setscheduler") or os.geteuid() != 0, reason="raising priority needs root")


@needs_realtime
def test_a_real_time_thread_is_put_back_to_normal():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # what SVT-AV1 does to its caller
    try:
        normal_priority()
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@needs_realtime
def test_a_thread_started_while_the_caller_was_real_time_is_put_back_too():
    """Threads inherit the policy of the thread that starts them and keep it after the parent is reset."""
    import threading

    release, policy_seen = threading.Event(), []

    def report_own_policy_when_released() -> None:
        release.wait(5)
        policy_seen.append(os.sched_getscheduler(0))

    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    try:
        worker = threading.Thread(target=report_own_policy_when_released)
        worker.start()
        normal_priority()
        release.set()
        worker.join()
        assert os.sched_getscheduler(0) == os.SCHED_OTHER and policy_seen == [os.SCHED_OTHER]
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def test_a_normal_thread_stays_normal():
    normal_priority()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@needs_realtime
def test_starting_a_rig_puts_its_driver_back_to_normal(tmp_path):
    """The thread that starts a rig busy-waits on its servo replies: it must not stay real-time."""
    from course_lib.sim.rig import start_rig

    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    try:
        with start_rig(tmp_path / "rig"):
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@needs_realtime
def test_a_policy_server_started_from_a_real_time_thread_runs_normal_and_stops_on_ctrl_c():
    import signal
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(prefix="sched-") as folder:
        socket_path = Path(folder) / "policy.sock"
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        try:
            server = subprocess.Popen([sys.executable, "-m", "course_lib.deploy.server", "--kind", "dummy",
                                       "--socket", str(socket_path)], stdout=subprocess.PIPE, text=True)
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        try:
            assert "serving the dummy policy" in server.stdout.readline()
            assert os.sched_getscheduler(server.pid) == os.SCHED_OTHER
            server.send_signal(signal.SIGINT)
            assert server.wait(30) == 0 and not socket_path.exists()
        finally:
            server.kill()
            server.wait()
