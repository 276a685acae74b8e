"""``SO100PickPlaceEnv``: the simulated pick-and-place task behind the gymnasium API.

The observation and action layout follows what LeRobot's env wrappers expect: ``pixels`` (one
HWC uint8 image per camera), ``agent_pos`` (joint state), optional ``environment_state``
(the privileged pose of the cube the task names), joint-position actions in LeRobot units, ``info["is_success"]`` and a
``task`` attribute with the language instruction.
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from course_lib.sim.scene import CAMERAS, SO100Sim, check_color, task_for
from course_lib.sim.units import LOWER_LIMITS, MOTOR_NAMES, UPPER_LIMITS

ENV_ID = "course_lib/SO100PickPlace-v0"
CUBE_POSE_SIZE = 7  # xyz + quaternion (w, x, y, z)


class SO100PickPlaceEnv(gym.Env):
    """Pick the ``cube_color`` cube and place it in the bin; one action per 30 Hz control step."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": SO100Sim.render_fps}

    def __init__(
        self,
        cube_color: str = "red",
        cameras: tuple[str, ...] = ("front",),
        image_size: tuple[int, int] = (480, 640),
        max_episode_steps: int = 300,
        privileged_state: bool = False,
        render_mode: str = "rgb_array",
    ):
        check_color(cube_color)
        for camera in cameras:
            if camera not in CAMERAS:
                raise ValueError(f"unknown camera {camera!r}; valid cameras: {', '.join(CAMERAS)}")
        self.sim = SO100Sim()
        self.cube_color = cube_color
        self.cameras = tuple(cameras)
        self.image_size = tuple(image_size)
        self.max_episode_steps = max_episode_steps
        self.privileged_state = privileged_state
        self.render_mode = render_mode
        self.observation_space = self._make_observation_space()
        self.action_space = spaces.Box(
            LOWER_LIMITS.astype(np.float32), UPPER_LIMITS.astype(np.float32), dtype=np.float32
        )
        self._steps = 0
        self._clipped_actions = 0

    @property
    def task(self) -> str:
        """The language instruction, e.g. ``"pick the red cube and place it in the bin"``."""
        return task_for(self.cube_color)

    def _make_observation_space(self) -> spaces.Dict:
        height, width = self.image_size
        image = spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
        joints = spaces.Box(-np.inf, np.inf, (len(MOTOR_NAMES),), dtype=np.float32)
        observation = {
            "pixels": spaces.Dict({camera: image for camera in self.cameras}),
            "agent_pos": joints,
        }
        if self.privileged_state:
            observation["environment_state"] = spaces.Box(-np.inf, np.inf, (CUBE_POSE_SIZE,), np.float32)
        return spaces.Dict(observation)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``options`` may set ``cube_color`` and pin the cube with ``cube_xy``."""
        super().reset(seed=seed)
        options = options or {}
        self.cube_color = options.get("cube_color", self.cube_color)
        check_color(self.cube_color)
        # A given seed lays out the same scene as ``SO100Sim.reset(seed)``; without one, the next
        # layout comes from gymnasium's generator, so unseeded resets continue the seeded sequence.
        scene_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        self.sim.reset(scene_seed, cube_color=self.cube_color, cube_xy=options.get("cube_xy"))
        self._steps = 0
        self._clipped_actions = 0
        return self._observation(), self._info()

    def step(self, action: np.ndarray):
        self._clipped_actions += self.sim.apply_action(action)
        self.sim.advance(self.sim.control_dt)
        self._steps += 1
        success = self.sim.is_success(self.cube_color)
        truncated = not success and self._steps >= self.max_episode_steps
        reward = 1.0 if success else 0.0
        return self._observation(), reward, success, truncated, self._info(success)

    def render(self) -> np.ndarray:
        """The front camera's image at the env's image size."""
        return self.sim.render("front", *self.image_size)

    def close(self) -> None:
        self.sim.close()

    def _observation(self) -> dict:
        observation = {
            "pixels": {camera: self.sim.render(camera, *self.image_size) for camera in self.cameras},
            "agent_pos": self.sim.joint_positions().astype(np.float32),
        }
        if self.privileged_state:
            observation["environment_state"] = self.sim.cube_pose(self.cube_color).astype(np.float32)
        return observation

    def _info(self, success: bool = False) -> dict:
        return {"is_success": success, "clipped_actions": self._clipped_actions}


def register_env() -> None:
    """Register ``course_lib/SO100PickPlace-v0`` with gymnasium (safe to call repeatedly)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="course_lib.sim.env:SO100PickPlaceEnv")


register_env()
