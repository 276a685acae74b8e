"""Teleoperation from a notebook: record one episode in the background while a learner drives a leader arm."""

from __future__ import annotations

import threading
import time

import numpy as np

from course_lib.record.config import RecordConfig
from course_lib.record.saving import save_episode_safely
from course_lib.record.writer import add_frame, dataset_features, make_robot, open_dataset
from course_lib.robots import SO100SimRobot
from course_lib.sim import task_for
from course_lib.sim.randomize import look_for_episode


class TeleopRecorder:
    """Record one episode in the background while a learner drives a leader arm from a notebook.

    A notebook cell that loops would block the kernel, and slider moves would wait until it
    ends; so the control loop runs in a thread, at the dataset's fps, and the notebook stays free.
    The robot is connected inside that thread because an OpenGL context belongs to the thread that
    made it.
    """

    def __init__(self, config: RecordConfig, leader, color: str = "red"):
        self.config, self.leader, self.color = config, leader, color
        self.latest_frame: np.ndarray | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.succeeded = False

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="teleop-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            robot = make_robot(self.config)
            self.dataset = open_dataset(self.config, dataset_features(robot, self.config.privileged_state))
            robot.connect()
            seed = self.config.seed
            robot.sim.reset(seed=seed, cube_color=self.color, look=look_for_episode(seed, self.config.randomize))
            self.leader.connect()
            self._loop(robot, task_for(self.color))
            self.succeeded = robot.sim.is_success(self.color)
            robot.disconnect()
        except BaseException as error:  # handed to the notebook thread by stop()
            self._error = error

    def _loop(self, robot: SO100SimRobot, task: str) -> None:
        period = 1.0 / self.config.fps
        while not self._stop.is_set():
            tick = time.perf_counter()
            observation = robot.get_observation()
            action = self.leader.get_action()
            robot.send_action(action)
            add_frame(self.dataset, observation, action, task)
            self.latest_frame = observation.get(self.config.cameras[0]) if self.config.cameras else None
            time.sleep(max(0.0, period - (time.perf_counter() - tick)))

    def stop(self, save_if_successful: bool = True, save_anyway: bool = False) -> bool:
        """End the episode; save it when it succeeded (or ``save_anyway``). Return whether it was saved."""
        self._stop.set()
        self._thread.join()
        if self._error is not None:
            raise self._error
        keep = save_anyway or (save_if_successful and self.succeeded)
        if keep:
            save_episode_safely(self.dataset, self.config).finalize()
        else:
            self.dataset.clear_episode_buffer()
            self.dataset.finalize()
        return keep
