"""Does the trained policy actually solve the task? Run it in the simulator and count.

A low validation loss is not success: a policy can predict the average motion well and still
miss every cube. The only honest number is the success rate over many seeded episodes, with its
uncertainty (:mod:`course_lib.evaluate.stats`).

We drive LeRobot's own evaluation loop (``eval_policy`` from ``lerobot-eval``) on our simulated
env (``SO100SimEnvConfig``, i.e. ``--env.type=so100_sim``), so the numbers here are the numbers
``lerobot-eval --policy.path=<checkpoint>/pretrained_model --env.type=so100_sim`` reports. Seeds start
at ``start_seed`` (default 10 000), far from the seeds a recorder uses for training episodes.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from course_lib.evaluate.checkpoints import is_vla_run, load_policy
from course_lib.evaluate.stats import EvalResult, wilson_interval
from course_lib.scenes import DEFAULT_START_SEED

# LeRobot, torch and the simulator are imported inside the functions that use them: importing them
# takes 10-15 s, which `python -m course_lib.evaluate --help` or a mistyped argument should not wait for.


def check_episode_counts(n_episodes: int, n_videos: int = 0) -> None:
    """Refuse impossible counts at once, not after loading the model (or running every episode)."""
    if n_episodes < 1:
        raise ValueError(f"The number of episodes must be at least 1, got {n_episodes}: a success rate "
                         "needs at least one episode (use 100 for a number worth comparing).")
    if n_videos < 0:
        raise ValueError(f"The number of videos must be 0 or more, got {n_videos}.")


def env_config_for(policy, cube_color: str = "red", episode_length: int = 300):
    """An env (``SO100SimEnvConfig``) that provides what the policy was trained on: its cameras, at
    their size, and the privileged cube poses if the policy reads ``observation.environment_state``."""
    from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES

    from course_lib.envs import SO100SimEnvConfig

    image_shapes = {name.removeprefix(f"{OBS_IMAGES}."): feature.shape
                    for name, feature in policy.config.input_features.items() if name.startswith(OBS_IMAGES)}
    cameras = tuple(image_shapes) or ("front",)  # the env always renders one camera
    _, height, width = next(iter(image_shapes.values()), (3, 96, 128))
    return SO100SimEnvConfig(
        cube_color=cube_color, cameras=cameras, observation_height=height, observation_width=width,
        episode_length=episode_length, privileged_state=OBS_ENV_STATE in policy.config.input_features,
    )


@contextlib.contextmanager
def per_step_bars_hidden():
    """LeRobot's rollout draws a progress bar per episode step; in a notebook that is thousands of lines.

    The bars go to stderr, so they are captured for the duration; errors still raise as usual.
    """
    with contextlib.redirect_stderr(io.StringIO()):
        yield


def _vector_env(env_config):
    from lerobot.envs import make_env

    envs = make_env(env_config, n_envs=1)
    return envs, next(iter(next(iter(envs.values())).values()))


def evaluate(
    checkpoint: Path,
    n_episodes: int = 100,
    start_seed: int = DEFAULT_START_SEED,
    cube_color: str = "red",
    episode_length: int = 300,
    videos_dir: Path | None = None,
    n_videos: int = 0,
    device: str = "cpu",
    n_action_steps: int | None = None,
    temporal_ensemble: float | None = None,
    base_dir: Path | None = None,
) -> EvalResult:
    """Run ``n_episodes`` seeded episodes with LeRobot's ``eval_policy``; optionally save ``n_videos`` mp4s.

    A VLA run of ``course_lib.vla.train`` (not a LeRobot policy) is rolled out on the same seeded
    scenes by :func:`course_lib.rollout.run_episodes` instead (no videos: use ``rollout.episode_video``).
    ``base_dir``: the base of a LoRA run, where it is now if it moved since training.
    """
    if is_vla_run(checkpoint):
        return evaluate_vla(checkpoint, n_episodes, start_seed, cube_color, episode_length, base_dir)
    import torch
    from lerobot.envs import close_envs, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    check_episode_counts(n_episodes, n_videos)
    policy, preprocessor, postprocessor = load_policy(checkpoint, device, n_action_steps, temporal_ensemble, base_dir)
    env_config = env_config_for(policy, cube_color, episode_length)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_config, policy.config)
    envs, env = _vector_env(env_config)
    try:
        with torch.no_grad(), per_step_bars_hidden():
            info = eval_policy(env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor,
                               n_episodes=n_episodes, start_seed=start_seed, max_episodes_rendered=n_videos,
                               videos_dir=Path(videos_dir) if videos_dir else None)
    finally:
        close_envs(envs)
    successes = [bool(episode["success"]) for episode in info["per_episode"]]
    return EvalResult(
        successes=successes, seeds=[episode["seed"] for episode in info["per_episode"]],
        success_rate=float(np.mean(successes)), interval=wilson_interval(sum(successes), len(successes)),
        wall_s=info["aggregated"]["eval_s"], video_paths=info.get("video_paths", []),
    )


def evaluate_vla(folder: Path, n_episodes: int = 100, start_seed: int = DEFAULT_START_SEED, cube_color: str = "red",
                 episode_length: int = 300, base_dir: Path | None = None) -> EvalResult:
    """A course VLA on ``n_episodes`` seeded scenes, batched: the numbers ``evaluate`` gives a LeRobot policy."""
    import time

    from course_lib.rollout import run_episodes, seeded_scenes, summarize
    from course_lib.vla.policy import VLAPolicy

    check_episode_counts(n_episodes)
    start = time.perf_counter()
    outcomes = run_episodes(VLAPolicy.from_folder(folder, base_dir=base_dir), seeded_scenes(cube_color, n_episodes, start_seed),
                            episode_length=episode_length)
    return summarize(outcomes, time.perf_counter() - start)


def episode_frames(
    checkpoint: Path, seed: int = DEFAULT_START_SEED, cube_color: str = "red", episode_length: int = 300,
) -> tuple[np.ndarray, bool]:
    """The front-camera frames ``(T, H, W, 3)`` of one episode and whether it succeeded, for a video.

    The video starts on the reset scene and ends on the episode's last step (the success, or the
    step limit), not on the next episode's scene that the vector env's auto-reset lays out.
    """
    import torch
    from lerobot.envs import close_envs, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    policy, preprocessor, postprocessor = load_policy(checkpoint)
    env_config = env_config_for(policy, cube_color, episode_length)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_config, policy.config)
    envs, env = _vector_env(env_config)
    env.envs[0] = camera = first_episode_camera(env.envs[0])
    try:
        policy.reset()
        with torch.no_grad(), per_step_bars_hidden():
            data = rollout(env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor,
                           seeds=[seed])
    finally:
        close_envs(envs)
    return np.stack(camera.frames), bool(data["success"].any())


def first_episode_camera(env):
    """Wrap one sub-env of a vector env so that it films its first episode, terminal step included.

    LeRobot's vector envs auto-reset a sub-env in the same ``step`` call that ends its episode
    (``AutoresetMode.SAME_STEP``), so a ``render_callback`` run after ``step`` already sees the
    next episode's scene. Inside the vector env, this wrapper renders before that reset happens.
    """
    import gymnasium as gym

    class FirstEpisodeCamera(gym.Wrapper):
        def __init__(self, inner):
            super().__init__(inner)
            self.frames: list[np.ndarray] = []
            self.resets = 0

        def reset(self, **kwargs):
            result = self.env.reset(**kwargs)
            self.resets += 1
            self._film()
            return result

        def step(self, action):
            result = self.env.step(action)
            self._film()
            return result

        def _film(self) -> None:
            if self.resets == 1:
                self.frames.append(self.env.render())

    return FirstEpisodeCamera(env)

