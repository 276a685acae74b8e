"""Leader arms for the simulated SO-100, as LeRobot ``Teleoperator`` classes.

On hardware a person moves a *leader* arm and the follower copies its joint angles. In the
simulator two stand-ins play that person:

- :class:`SO100ExpertLeader` (``--teleop.type=so100_expert_leader``): a scripted expert that
  solves the task. It behaves like a patient demonstrator working with ``lerobot-record``: it
  listens for the recorder's announcements ("Recording episode 3", "Reset the environment", the
  lines ``--play_sounds=true`` speaks to a person), performs one pick-and-place in each recorded
  episode, and in each reset period lays out a new scene (as a person would put the cube back
  somewhere else) and waits at home.
- :class:`SO100SliderLeader` (``--teleop.type=so100_slider_leader``): one slider per joint, for a
  learner to drive the arm by hand from a notebook.

The expert finds the simulated follower through its session name, so it only works with
``--robot.type=so100_sim`` in the same process; the sliders drive any SO-100 follower.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig
from lerobot.utils.errors import DeviceNotConnectedError

from course_lib.robots.so100_sim import SimSession, running_session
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


# What lerobot-record 0.6.1 announces (``log_say``, lerobot/scripts/lerobot_record.py) just before
# each recorded episode and each reset period; a test runs the real recorder against these.
RECORDING_CUE = "Recording episode"
RESET_CUE = "Reset the environment"
SETTLE_S = 0.5
"""Time after the expert's plan for the arm to come to rest: an episode ends still, the task done."""
MIN_EPISODE_TIME_S = 8.0
"""Shortest ``episode_time_s`` that holds a whole demonstration: the plan (6.6 s) plus ``SETTLE_S``,
with room for a loop that stalls now and then (a test checks the margin)."""
SLOW_FRAMES_PER_CALL = 1.5
"""Above this many simulated frames per recorded frame, the leader warns that the loop ran slow."""


@TeleoperatorConfig.register_subclass("so100_expert_leader")
@dataclass
class SO100ExpertLeaderConfig(TeleoperatorConfig):
    """Pass the same ``episode_time_s`` as ``--dataset.episode_time_s``."""

    session: str = "so100_sim"
    episode_time_s: float = 12.0
    """How long lerobot-record records each episode: the leader refuses a demo that cannot finish in it."""

    def __post_init__(self) -> None:
        if self.episode_time_s < MIN_EPISODE_TIME_S:
            raise ValueError(
                f"episode_time_s={self.episode_time_s} is too short for a whole pick-and-place: use at least "
                f"{MIN_EPISODE_TIME_S} s, for both --teleop.episode_time_s and --dataset.episode_time_s"
            )


class _RecordCues(logging.Handler):
    """Hears lerobot-record's announcements and tells the leader which period begins."""

    def __init__(self, leader: SO100ExpertLeader):
        super().__init__(logging.INFO)
        self.leader = leader

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if message.startswith(RECORDING_CUE):
            self.leader.begin_episode()
        elif message == RESET_CUE:
            self.leader.begin_reset()


class SO100ExpertLeader(_SimLeader):
    """A scripted demonstrator in step with ``lerobot-record``'s record/reset periods.

    The periods come from the recorder itself (its announcements, or :meth:`begin_episode` /
    :meth:`begin_reset` when called directly), so the leader never counts frames or seconds that
    could drift from the recorder's. Within an episode the expert's plan is followed by simulated
    time, which the real-time follower keeps in step with the wall clock: a slow loop records fewer
    frames of the same complete demonstration. A demo that cannot finish within ``episode_time_s``
    is refused with an error (lerobot-record then keeps the episodes saved before it). Without any
    announcement (``lerobot-teleoperate``) the first call starts one demonstration.
    """

    config_class = SO100ExpertLeaderConfig
    name = "so100_expert_leader"

    def __init__(self, config: SO100ExpertLeaderConfig):
        super().__init__(config)
        self._cues = _RecordCues(self)
        self._pending: str | None = "episode"
        self._in_reset = False
        self._scene_used = False
        self.expert: ScriptedExpert | None = None

    def connect(self, calibrate: bool = True) -> None:
        super().connect(calibrate)
        logging.getLogger().addHandler(self._cues)

    def disconnect(self) -> None:
        logging.getLogger().removeHandler(self._cues)
        super().disconnect()

    def begin_episode(self) -> None:
        """A recorded episode starts with the next call: perform one demonstration."""
        self._pending = "episode"

    def begin_reset(self) -> None:
        """A reset period starts with the next call: lay out a new scene and wait at home."""
        self._pending = "reset"

    def get_action(self) -> dict[str, float]:
        self._check_connected()
        session = running_session(self.config.session)
        if self._pending == "reset":
            session.new_scene()
            self._in_reset, self._scene_used, self.expert = True, False, None
        elif self._pending == "episode":
            self._start_demo(session)
        self._pending = None
        target = HOME_POSE if self._in_reset else self._demo_target(session)
        return dict(zip(FEATURE_NAMES, np.asarray(target, dtype=float).tolist()))

    def _start_demo(self, session: SimSession) -> None:
        """Plan from the scene as it is now; it must be a fresh one."""
        if self._scene_used:
            raise RuntimeError(
                "a new episode started in the scene of the previous one: the expert leader lays out each "
                "scene during the reset period, so give lerobot-record one (--dataset.reset_time_s=2)"
            )
        self.expert = ScriptedExpert(session.sim, session.cube_color)
        self._demo_s = self.expert.n_planned_steps * session.sim.control_dt + SETTLE_S
        self._in_reset, self._scene_used = False, True
        self._start_sim_s, self._start_wall_s = session.sim.time, session.clock()
        self._handed, self._calls, self._settled = 0, 0, False

    def _demo_target(self, session: SimSession) -> np.ndarray:
        """The plan's command for the simulated time reached (the final pose once it is done)."""
        elapsed_s = session.sim.time - self._start_sim_s
        self._calls += 1
        self._check_in_time(session, elapsed_s)
        step = round(elapsed_s / session.sim.control_dt)
        while self._handed <= step:  # skips the rows a slow loop had no frame for
            self._command = self.expert.act()
            self._handed += 1
        return self._command

    def _check_in_time(self, session: SimSession, elapsed_s: float) -> None:
        """Refuse a demo the episode will cut; once it is done, say if the loop was slow."""
        wall_s = session.clock() - self._start_wall_s
        if self._demo_s - elapsed_s > self.config.episode_time_s - wall_s:
            raise RuntimeError(
                f"the record loop is too slow for a whole demonstration: after {wall_s:.1f} s of the "
                f"{self.config.episode_time_s} s episode only {elapsed_s:.1f} of its {self._demo_s:.1f} s were "
                f"simulated. Lower the camera resolution, close other programs, or raise "
                f"--dataset.episode_time_s and --teleop.episode_time_s. The episodes saved so far are kept."
            )
        if not self._settled and elapsed_s >= self._demo_s:
            self._settled = True
            frames_per_call = elapsed_s / session.sim.control_dt / self._calls
            if frames_per_call > SLOW_FRAMES_PER_CALL:
                logging.warning(
                    f"so100_expert_leader: the demonstration is complete, but the record loop ran at "
                    f"{self._calls / wall_s:.1f} Hz, so each recorded frame spans {frames_per_call:.1f} simulated "
                    f"frames (the dataset's timestamps assume one). Lower the camera resolution or free the CPU "
                    f"for smoother data."
                )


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
