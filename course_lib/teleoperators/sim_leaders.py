"""Leader arms for the simulated SO-100, as LeRobot ``Teleoperator`` classes.

On hardware a person moves a *leader* arm and the follower copies its joint angles. In the
simulator two stand-ins play that person:

- :class:`SO100ExpertLeader` (``--teleop.type=so100_expert_leader``): a scripted expert that
  solves the task. It behaves like a patient demonstrator working with ``lerobot-record``: during
  each recorded episode it performs one pick-and-place; during the reset period that follows it
  lays out a new scene (as a person would put the cube back somewhere else) and waits at home.
- :class:`SO100SliderLeader` (``--teleop.type=so100_slider_leader``): one slider per joint, for a
  learner to drive the arm by hand from a notebook.

The expert finds the simulated follower through its session name, so it only works with
``--robot.type=so100_sim`` in the same process; the sliders drive any SO-100 follower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig
from lerobot.utils.errors import DeviceNotConnectedError

from course_lib.robots.so100_sim import DEFAULT_FPS, running_session
from course_lib.sim import JOINT_LIMITS, ScriptedExpert
from course_lib.sim.scene import HOME_POSE
from course_lib.sim.units import FEATURE_NAMES, MOTOR_NAMES


class _SimLeader(Teleoperator):
    """What both simulated leaders share: joint-position actions and no feedback or calibration."""

    def __init__(self, config: TeleoperatorConfig):
        super().__init__(config)
        self.config = config
        self._connected = False

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(FEATURE_NAMES, float)

    @property
    def feedback_features(self) -> dict[str, type]:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to do: a virtual leader's angles are exact."""

    def configure(self) -> None:
        """Nothing to do: a virtual leader has no motors to configure."""

    def connect(self, calibrate: bool = True) -> None:
        # LeRobot connects the leader before the follower, so the simulation is looked up later,
        # on the first get_action().
        self._connected = True

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """A virtual leader has no motors to push back with."""

    def disconnect(self) -> None:
        self._connected = False

    def _check_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")


@TeleoperatorConfig.register_subclass("so100_expert_leader")
@dataclass
class SO100ExpertLeaderConfig(TeleoperatorConfig):
    """Pass the same episode and reset times as ``--dataset.episode_time_s`` / ``reset_time_s``."""

    session: str = "so100_sim"
    fps: int = DEFAULT_FPS
    episode_time_s: float = 12.0
    reset_time_s: float = 2.0

    def __post_init__(self) -> None:
        if self.reset_time_s * self.fps < 1:
            raise ValueError(
                "the expert leader lays out the next scene during the reset period: use "
                "reset_time_s of at least one frame, and the same value for --dataset.reset_time_s"
            )


class SO100ExpertLeader(_SimLeader):
    """A scripted demonstrator in step with ``lerobot-record``'s record/reset rhythm."""

    config_class = SO100ExpertLeaderConfig
    name = "so100_expert_leader"

    def __init__(self, config: SO100ExpertLeaderConfig):
        super().__init__(config)
        self.episode_steps = math.ceil(config.episode_time_s * config.fps)
        self.cycle_steps = self.episode_steps + math.ceil(config.reset_time_s * config.fps)
        self.steps = 0
        self.expert: ScriptedExpert | None = None

    def get_action(self) -> dict[str, float]:
        self._check_connected()
        session = running_session(self.config.session)
        phase_step = self.steps % self.cycle_steps
        self.steps += 1
        if phase_step == 0:
            self.expert = ScriptedExpert(session.sim, session.cube_color)  # plans from the scene as it is now
        if phase_step == self.episode_steps:
            session.new_scene()
            self.expert = None
        target = self.expert.act() if self.expert is not None else HOME_POSE
        return dict(zip(FEATURE_NAMES, np.asarray(target, dtype=float).tolist()))


@TeleoperatorConfig.register_subclass("so100_slider_leader")
@dataclass
class SO100SliderLeaderConfig(TeleoperatorConfig):
    """No settings: the sliders start at the arm's home pose."""


class SO100SliderLeader(_SimLeader):
    """Joint targets set by hand: call :meth:`sliders` in a notebook, or :meth:`set_targets`."""

    config_class = SO100SliderLeaderConfig
    name = "so100_slider_leader"

    def __init__(self, config: SO100SliderLeaderConfig):
        super().__init__(config)
        self.targets = dict(zip(FEATURE_NAMES, HOME_POSE.astype(float).tolist()))

    def set_targets(self, targets: dict[str, float]) -> None:
        """Move the virtual leader; values outside a joint's range are refused, naming the range."""
        for name, value in targets.items():
            if name not in self.targets:
                raise KeyError(f"unknown joint {name!r}; valid joints: {', '.join(FEATURE_NAMES)}")
            low, high = JOINT_LIMITS[name.removesuffix(".pos")]
            if not low <= value <= high:
                raise ValueError(f"{name}={value} is outside its range [{low}, {high}]")
            self.targets[name] = float(value)

    def sliders(self):
        """An ipywidgets panel, one slider per joint, that moves this leader as you drag."""
        import ipywidgets as widgets

        panel = []
        for motor in MOTOR_NAMES:
            low, high = JOINT_LIMITS[motor]
            slider = widgets.FloatSlider(value=self.targets[f"{motor}.pos"], min=low, max=high, step=0.5,
                                         description=motor, continuous_update=True)
            slider.observe(lambda change, key=f"{motor}.pos": self.set_targets({key: change["new"]}), names="value")
            panel.append(slider)
        return widgets.VBox(panel)

    def get_action(self) -> dict[str, float]:
        self._check_connected()
        return dict(self.targets)
