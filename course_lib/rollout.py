"""Roll any policy out in the simulator on named, seeded scenes — many episodes side by side.

This is the course's one rollout engine: every success rate it reports (``course_lib.evaluate``, the
suites, the VLA studies) is counted here. LeRobot's own ``eval_policy`` (``lerobot-eval``) takes LeRobot
policies only; the VLAs of notebook 04b are transformers models, and comparing them with ACT is only fair
on the *same* scenes. So this module defines one small interface every policy is wrapped in
(:class:`BatchPolicy`) and one loop that runs it on a list of :class:`~course_lib.scenes.Scene` s (defined
in :mod:`course_lib.scenes`, re-exported here). ``SO100PickPlaceEnv.reset(seed=…)`` lays out the same scene
as ``lerobot-eval`` does for that seed, and a LeRobot checkpoint sends the arm ``eval_policy``'s actions bit
for bit (``tests/test_evaluate.py`` runs both engines and compares), so the numbers agree with
``lerobot-eval``'s.

Episodes run in lock-step batches (``n_envs`` at a time): a VLA decodes its action tokens for the
whole batch in one call, which on a CPU costs little more than decoding for one episode.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm.auto import tqdm

from course_lib.evaluate.failures import FirstClose, GroundTruth, classify_failure, first_close, tilt
from course_lib.evaluate.stats import EvalResult, wilson_interval
from course_lib.scenes import DEFAULT_START_SEED, Scene, seeded_scenes
from course_lib.sim.look import Look

__all__ = ["DEFAULT_IMAGE_SIZE", "DEFAULT_START_SEED", "BatchPolicy", "EpisodeOutcome", "LeRobotBatchPolicy", "Scene",
           "episode_video", "load_outcomes", "render_settings", "run_episodes", "save_outcomes", "seeded_scenes",
           "stack_observations", "summarize"]


PRIVILEGED_KEY = "observation.environment_state"  # lerobot.utils.constants.OBS_ENV_STATE, without importing LeRobot
DEFAULT_IMAGE_SIZE = (96, 128)
"""Height and width of the camera frames of the course's datasets at the smoke and workshop scales."""


class BatchPolicy(Protocol):
    """What the rollout loop needs from a policy: start a batch, then one action per env per step."""

    def reset(self, n_envs: int) -> None:
        """Forget everything about the previous batch (action queues, chunk buffers)."""

    def act(self, observations: dict[str, np.ndarray], tasks: list[str], active: np.ndarray) -> np.ndarray:
        """``observations``: ``{"front": (B, H, W, 3) uint8, "state": (B, 6) float32}`` → ``(B, 6)`` actions.

        One image per camera the policy names in an optional ``cameras`` attribute (default: ``front``);
        with a true ``privileged_state`` attribute, also ``"environment_state"``: the task cube's pose (B, 7).
        ``active`` marks the episodes still running; a policy may skip work for the others (their
        actions are ignored).
        """


@dataclass
class EpisodeOutcome:
    """How one episode ended, from the simulator's ground truth."""

    scene: Scene
    success: bool
    steps: int
    wrong_cube: bool
    """Another cube than the named one ended in the bin (a grounding failure)."""
    failure_mode: str | None = None
    """Why it failed, one of ``course_lib.evaluate.failures.FAILURE_MODES``; ``None`` on success."""
    failure_step: int | None = None
    """The control step where the failure happened (see ``classify_failure``); ``None`` on success."""
    time_to_success_s: float | None = None
    """Simulated seconds until the cube rested in the bin; ``None`` on failure."""
    first_close: FirstClose | None = None
    """Where the grasp point was when the jaws first closed (``None``: they never did), success or not."""
    state_clipped: int = 0
    """Joint-state readings the policy had to clip to its training statistics (a pose it never saw), if it says."""


def render_settings(policy, image_size: tuple[int, int] | None = None) -> tuple[tuple[int, int], tuple[str, ...]]:
    """What to render for ``policy``: ``image_size`` or its own ``render_size``, and its ``cameras``.

    Without those attributes, the course's 96×128 front camera.
    """
    return image_size or getattr(policy, "render_size", DEFAULT_IMAGE_SIZE), getattr(policy, "cameras", ("front",))


class _Envs:
    """``n`` simulated envs rendering what ``policy`` was trained on (and the cube's pose, if it reads it)."""

    def __init__(self, n: int, policy, image_size: tuple[int, int] | None, episode_length: int):
        from course_lib.sim import SO100PickPlaceEnv

        size, self.cameras = render_settings(policy, image_size)
        privileged = getattr(policy, "privileged_state", False)
        self.envs = [SO100PickPlaceEnv(cameras=self.cameras, image_size=size, episode_length=episode_length,
                                       privileged_state=privileged) for _ in range(n)]

    def reset(self, scenes: list[Scene]) -> list[dict]:
        observations = []
        for env, scene in zip(self.envs, scenes):
            options = {"cube_color": scene.cube_color, "cubes": scene.cubes, "cube_xy": scene.cube_xy,
                       "look": scene.look}
            observation, _ = env.reset(seed=scene.seed, options=options)
            observations.append(observation)
        return observations

    def close(self) -> None:
        for env in self.envs:
            env.close()


def stack_observations(observations: list[dict], cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Env observations as one batch for a policy: ``{camera: (B, H, W, 3) uint8, ..., "state": (B, 6) float32}``,
    and ``"environment_state"`` (B, 7) when the envs give the cube's pose (a privileged policy)."""
    batch = {camera: np.stack([o["pixels"][camera] for o in observations]) for camera in cameras}
    batch["state"] = np.stack([o["agent_pos"] for o in observations]).astype(np.float32)
    if "environment_state" in observations[0]:
        batch["environment_state"] = np.stack([o["environment_state"] for o in observations]).astype(np.float32)
    return batch


def _check_actions(actions: np.ndarray, n: int) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != (n, 6) or not np.all(np.isfinite(actions)):
        raise ValueError(f"the policy must return {n} finite 6-joint actions, got shape {actions.shape} "
                         f"with {int(np.sum(~np.isfinite(actions)))} non-finite values")
    return actions


def _ground_truth(sim, target: str) -> GroundTruth:
    """What :func:`~course_lib.evaluate.failures.classify_failure` needs from one step: a few reads of the state."""
    from course_lib.sim.units import GRIPPER_INDEX

    pose = sim.cube_pose(target)
    others = [color for color in sim.cubes_on_table() if color != target]
    return GroundTruth(grasp=sim.grasp_position(), gripper=float(sim.joint_positions()[GRIPPER_INDEX]),
                       target=pose[:3], target_tilt=tilt(pose[3:]), target_held=sim.cube_touches_jaws(target),
                       other_heights=tuple(float(sim.cube_pose(c)[2]) for c in others),
                       other_in_bin=any(sim.is_success(c) for c in others))


def _outcome(scene: Scene, success: bool, trace: list[GroundTruth], control_dt: float) -> EpisodeOutcome:
    failure = classify_failure(trace, success)
    return EpisodeOutcome(scene, success, len(trace), wrong_cube=trace[-1].other_in_bin,
                          failure_mode=failure.mode if failure else None,
                          failure_step=failure.step if failure else None,
                          time_to_success_s=len(trace) * control_dt if success else None,
                          first_close=first_close(trace))


def _run_batch(policy: BatchPolicy, envs: _Envs, scenes: list[Scene]) -> list[EpisodeOutcome]:
    active_envs = envs.envs[: len(scenes)]
    observations = envs.reset(scenes)
    tasks = [scene.task for scene in scenes]
    policy.reset(len(scenes))
    done = np.zeros(len(scenes), dtype=bool)
    outcomes: list[EpisodeOutcome | None] = [None] * len(scenes)
    traces: list[list[GroundTruth]] = [[] for _ in scenes]
    while not done.all():
        actions = _check_actions(policy.act(stack_observations(observations, envs.cameras), tasks, ~done), len(scenes))
        for i, env in enumerate(active_envs):
            if done[i]:
                continue  # a finished episode keeps its last observation; its actions are ignored
            observations[i], _, success, truncated, _ = env.step(actions[i])
            traces[i].append(_ground_truth(env.sim, scenes[i].cube_color))
            if success or truncated:
                done[i] = True
                outcomes[i] = _outcome(scenes[i], bool(success), traces[i], env.sim.control_dt)
    clipped = getattr(policy, "state_clipped", None)  # a VLA counts them; other policies do not tokenize the state
    if clipped is not None:
        outcomes = [replace(outcome, state_clipped=int(count)) for outcome, count in zip(outcomes, clipped)]
    return outcomes  # type: ignore[return-value]


def run_episodes(policy: BatchPolicy, scenes: list[Scene], image_size: tuple[int, int] | None = None,
                 episode_length: int = 300, n_envs: int = 20, progress: bool = True) -> list[EpisodeOutcome]:
    """Roll ``policy`` out on every scene, ``n_envs`` episodes at a time; outcomes in scene order.

    ``image_size`` (height, width) defaults to the policy's own ``render_size`` if it has one (a
    LeRobot checkpoint's camera shape), else the course's 96×128.
    """
    if not scenes:
        raise ValueError("no scenes to run: pass at least one Scene (see seeded_scenes)")
    envs = _Envs(min(n_envs, len(scenes)), policy, image_size, episode_length)
    outcomes: list[EpisodeOutcome] = []
    try:
        with tqdm(total=len(scenes), desc="episodes", unit="episode", disable=not progress) as bar:
            for start in range(0, len(scenes), n_envs):
                batch = scenes[start:start + n_envs]
                with _torch_seeded(batch[0].seed):
                    outcomes += _run_batch(policy, envs, batch)
                bar.update(len(batch))
                bar.set_postfix(success=f"{np.mean([o.success for o in outcomes]):.0%}")
    finally:
        envs.close()
    return outcomes


@contextmanager
def _torch_seeded(seed: int) -> Iterator[None]:
    """Seed torch for one batch, leaving the caller's random state as it was.

    A policy that samples (SmolVLA's flow-matching noise, a Diffusion policy's denoising) draws from
    torch's generator; seeding it by the scene makes every evaluation of the same checkpoint on the
    same scenes give the same episodes, as a deterministic policy (ACT) does anyway.
    """
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def save_outcomes(outcomes: list[EpisodeOutcome], path: Path) -> None:
    """Every episode's outcome, scene included, as JSON: the record behind a published success rate."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(outcome) for outcome in outcomes], indent=1, default=str))


def load_outcomes(path: Path) -> list[EpisodeOutcome]:
    """Read back what :func:`save_outcomes` wrote, as the outcomes it saved (a pairing test can use them again)."""
    try:
        records = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read episode outcomes from {path} ({error}): write them with "
                         "`python -m course_lib.evaluate ... --episodes-file FILE`") from error
    return [_outcome_from_record(record) for record in records]


def _outcome_from_record(record: dict) -> EpisodeOutcome:
    def tuples(fields: dict) -> dict:  # JSON has lists where the dataclasses hold tuples
        return {name: tuple(value) if isinstance(value, list) else value for name, value in fields.items()}

    scene = tuples(record["scene"])
    if scene["look"] is not None:
        scene["look"] = Look(**tuples(scene["look"]))
    first_close = record["first_close"]
    return EpisodeOutcome(**{**record, "scene": Scene(**scene),
                             "first_close": None if first_close is None else FirstClose(*first_close)})


def summarize(outcomes: list[EpisodeOutcome], wall_s: float = 0.0) -> EvalResult:
    """The success rate of ``outcomes`` with its 95 % Wilson interval, as ``course_lib.evaluate`` reports it."""
    successes = [o.success for o in outcomes]
    return EvalResult(successes=successes, seeds=[o.scene.seed for o in outcomes],
                      success_rate=float(np.mean(successes)),
                      interval=wilson_interval(sum(successes), len(successes)), wall_s=wall_s)


class LeRobotBatchPolicy:
    """A LeRobot policy checkpoint (ACT, Diffusion, …) behind :class:`BatchPolicy`, with its own processors."""

    def __init__(self, checkpoint, device: str = "cpu", n_action_steps: int | None = None,
                 temporal_ensemble: float | None = None, base_dir: Path | None = None):
        from course_lib.evaluate.checkpoints import load_policy

        self.policy, self.preprocessor, self.postprocessor = load_policy(checkpoint, device, n_action_steps,
                                                                         temporal_ensemble, base_dir)
        self.image_keys = [k for k in self.policy.config.input_features if k.startswith("observation.images.")]
        self.privileged_state = PRIVILEGED_KEY in self.policy.config.input_features
        """The policy reads the true cube pose (``observation.environment_state``), so the envs must give it."""
        self.cameras = tuple(key.removeprefix("observation.images.") for key in self.image_keys) or ("front",)
        shapes = [self.policy.config.input_features[key].shape for key in self.image_keys]
        self.render_size = tuple(shapes[0][1:]) if shapes else DEFAULT_IMAGE_SIZE

    def reset(self, n_envs: int) -> None:
        self.policy.reset()

    def _batch(self, observations: dict[str, np.ndarray], tasks: list[str]) -> dict:
        import torch

        batch = {"observation.state": torch.from_numpy(observations["state"]), "task": tasks}
        for key, camera in zip(self.image_keys, self.cameras):
            # Contiguous, as LeRobot's preprocess_observation makes it: a strided image takes another convolution
            # path, and the actions then differ from lerobot-eval's in the last bit (tests/test_evaluate.py).
            batch[key] = torch.from_numpy(observations[camera]).permute(0, 3, 1, 2).contiguous().float() / 255.0
        if self.privileged_state:
            batch[PRIVILEGED_KEY] = torch.from_numpy(observations["environment_state"])
        return self.preprocessor(batch)

    def act(self, observations: dict[str, np.ndarray], tasks: list[str], active: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            action = self.policy.select_action(self._batch(observations, tasks))
            return self.postprocessor(action).cpu().numpy()

    def chunk(self, observations: dict[str, np.ndarray], tasks: list[str]) -> np.ndarray:
        """The whole predicted chunk ``(n, chunk_size, 6)`` in joint units, not only the next action."""
        import torch

        with torch.inference_mode():
            return self.postprocessor(self.policy.predict_action_chunk(self._batch(observations, tasks))).cpu().numpy()


def episode_video(policy: BatchPolicy, scene: Scene, image_size: tuple[int, int] | None = None,
                  video_size: tuple[int, int] = (240, 320), episode_length: int = 300) -> tuple[np.ndarray, bool]:
    """Front-camera frames ``(T, H, W, 3)`` of one episode at ``video_size`` and whether it succeeded.

    The policy sees ``image_size`` frames, as in training; the video is rendered larger for people.
    """
    envs = _Envs(1, policy, image_size, episode_length)
    env = envs.envs[0]
    try:
        observation = envs.reset([scene])[0]
        policy.reset(1)
        frames, success, truncated = [env.sim.render("front", *video_size)], False, False
        while not (success or truncated):
            images = stack_observations([observation], envs.cameras)
            action = _check_actions(policy.act(images, [scene.task], np.ones(1, bool)), 1)[0]
            observation, _, success, truncated, _ = env.step(action)
            frames.append(env.sim.render("front", *video_size))
    finally:
        envs.close()
    return np.stack(frames), bool(success)
