"""The emergency stops a person presses (course_lib.deploy.estop): a notebook button, Ctrl-C."""

from __future__ import annotations

import os
import signal
import tempfile
from pathlib import Path

import numpy as np
import pytest

from course_lib.deploy.client import PolicyClient
from course_lib.deploy.estop import BUTTON_REASON, EstopButton, stop_on_ctrl_c
from course_lib.deploy.policies import DummyPolicy
from course_lib.deploy.robot_client import run_episode
from course_lib.deploy.robots import SimRobot
from course_lib.deploy.safety import SafetyFilter
from course_lib.deploy.server import PolicyServer
from course_lib.sim import task_for


def test_the_button_stops_and_resumes_the_filter():
    safety = SafetyFilter()
    button = EstopButton(safety)
    button.stop_button.click()
    assert safety.emergency_stopped and button.status.value.startswith("STOPPED")
    button.resume_button.click()
    assert not safety.emergency_stopped and button.status.value == "running"


def test_a_press_in_the_middle_of_an_episode_holds_every_later_tick():
    safety, pressed_at = SafetyFilter(), 20
    button = EstopButton(safety)

    def press_at_tick(_observation, tick):
        if tick.step == pressed_at:
            button.stop_button.click()

    with tempfile.TemporaryDirectory(prefix="estop-") as folder:
        socket_path = Path(folder) / "policy.sock"
        robot = SimRobot(seed=0, cube_color="red", real_time=False)
        try:
            with PolicyServer(DummyPolicy(), socket_path=socket_path).start(), \
                    PolicyClient(socket_path=socket_path, timeout_s=5.0) as client:
                result = run_episode(client, robot, task_for("red"), seconds=2.0, safety=safety,
                                     stop_on_success=False, on_tick=press_at_tick)
        finally:
            robot.close()
    after = [tick for tick in result.trace.ticks if tick.step > pressed_at]
    assert after and all("estop" in tick.interventions for tick in after)
    assert np.allclose([tick.action for tick in after], after[0].action)  # one pose, held
    assert result.interventions["estop"] == len(after)
    assert BUTTON_REASON in safety.log[-1].detail


def test_the_first_ctrl_c_stops_the_arm_and_the_second_ends_the_program():
    safety, before = SafetyFilter(), signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), stop_on_ctrl_c(safety):
        os.kill(os.getpid(), signal.SIGINT)
        assert safety.emergency_stopped
        os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
