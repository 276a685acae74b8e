"""Does the trained policy actually solve the task? Run it in the simulator and count.

A low validation loss is not success: a policy can predict the average motion well and still
miss every cube. The only honest number is the success rate over many seeded episodes, with its
uncertainty (:mod:`course_lib.evaluate.stats`).

One engine runs every episode the course counts: :func:`course_lib.rollout.run_episodes`, which takes
any policy (ACT, Diffusion, SmolVLA, the course's VLA) and runs many episodes side by side. Seed ``s``
lays out the same scene as ``lerobot-eval --env.type=so100_sim`` does for that seed, and for a LeRobot
checkpoint the actions are LeRobot's ``eval_policy``'s bit for bit (``tests/test_evaluate.py`` keeps
the two engines honest), so the numbers here are the numbers ``lerobot-eval
--policy.path=<checkpoint>/pretrained_model --env.type=so100_sim`` reports. Seeds start at ``start_seed``
(default 10 000), far from the seeds a recorder uses for training episodes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from course_lib.evaluate.stats import EvalResult
from course_lib.evaluate.suites import suite_policy
from course_lib.scenes import DEFAULT_START_SEED, seeded_scenes

# LeRobot, torch and the simulator are imported inside the functions that use them: importing them
# takes 10-15 s, which `python -m course_lib.evaluate --help` or a mistyped argument should not wait for.

VIDEO_FPS = 30
"""The simulator's control rate: a video plays at the speed the arm moved."""


def check_episode_counts(n_episodes: int, n_videos: int = 0) -> None:
    """Refuse impossible counts at once, not after loading the model (or running every episode)."""
    if n_episodes < 1:
        raise ValueError(f"The number of episodes must be at least 1, got {n_episodes}: a success rate "
                         "needs at least one episode (use 100 for a number worth comparing).")
    if n_videos < 0:
        raise ValueError(f"The number of videos must be 0 or more, got {n_videos}.")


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
    """Run ``n_episodes`` seeded episodes of a checkpoint (LeRobot's or a course VLA); optionally film ``n_videos``.

    ``n_action_steps``/``temporal_ensemble`` set how a LeRobot checkpoint runs its chunks
    (:func:`~course_lib.evaluate.checkpoints.load_policy`); ``base_dir`` is the base of a LoRA run, where it
    is now if it moved since training. Videos are ``<videos_dir>/eval_episode_<i>.mp4``, as ``lerobot-eval``
    names them, filmed larger than the policy's camera.
    """
    from course_lib.rollout import run_episodes, summarize

    check_episode_counts(n_episodes, n_videos)
    if n_videos and videos_dir is None:
        raise ValueError(f"n_videos={n_videos} needs a folder to write them to: pass videos_dir (--videos-dir).")
    scenes = seeded_scenes(cube_color, n_episodes, start_seed)
    policy = suite_policy(str(checkpoint), scenes, n_action_steps=n_action_steps, temporal_ensemble=temporal_ensemble,
                          base_dir=base_dir, device=device)
    start = time.perf_counter()
    outcomes = run_episodes(policy, scenes, episode_length=episode_length)
    result = summarize(outcomes, time.perf_counter() - start)
    result.video_paths = [str(film_episode(policy, scene, Path(videos_dir) / f"eval_episode_{i}.mp4", episode_length))
                          for i, scene in enumerate(scenes[:n_videos])]
    return result


def film_episode(policy, scene, path: Path, episode_length: int = 300) -> Path:
    """Run ``scene`` once more, alone, and write it to ``path`` as an mp4.

    The same seeded scene as the counted episode; a deterministic policy (ACT) replays it, though a batch of
    episodes can round differently from one, so a film can now and then end otherwise than its count.
    """
    import mediapy

    from course_lib.rollout import episode_video

    frames, _ = episode_video(policy, scene, episode_length=episode_length)
    path.parent.mkdir(parents=True, exist_ok=True)
    mediapy.write_video(path, frames, fps=VIDEO_FPS)
    return path


def episode_frames(
    checkpoint: Path, seed: int = DEFAULT_START_SEED, cube_color: str = "red", episode_length: int = 300,
) -> tuple[np.ndarray, bool]:
    """The front-camera frames ``(T, H, W, 3)`` of one seeded episode and whether it succeeded, for a video.

    The video starts on the reset scene and ends on the episode's last step (the success, or the step limit).
    """
    from course_lib.rollout import episode_video

    scenes = seeded_scenes(cube_color, 1, seed)
    return episode_video(suite_policy(str(checkpoint), scenes), scenes[0], episode_length=episode_length)
