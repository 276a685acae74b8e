"""Validation: the checks of each episode, before a broken one silently poisons training.

Each check looks at one episode and returns ``(ok, detail)``: camera frames of the wrong shape or
not covering the episode, video frames that drift from their rows' timestamps, NaNs, an arm that
does not follow its actions, a wrong length or task, a start away from home, jumps, a task not
done, an episode that duplicates another. :func:`check_episode` runs them all on one episode,
:func:`validate_episodes` on many, with a report per episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
from lerobot.datasets import LeRobotDataset

from course_lib.datasets.episodes import _frame_range, camera_names, decode_camera, episode_frames
from course_lib.datasets.loading import ACTION, CAMERA_PREFIX, STATE
from course_lib.sim.scene import HOME_POSE


@dataclass(frozen=True)
class ValidationConfig:
    """Thresholds of :func:`validate_episodes`; the defaults suit SO-100 pick-and-place demos."""

    min_seconds: float = 1.0
    max_seconds: float = 60.0
    max_lag_frames: int = 5
    """The arm reaches a position target a few frames after it was sent; we search this many."""
    tracking_tolerance_deg: float = 5.0
    """Largest accepted median gap between a target and the position reached."""
    untracked_joints: tuple[str, ...] = ("gripper.pos",)
    """A gripper closed on a cube never reaches its target, so it is left out of the tracking check."""
    home_pose: tuple[float, ...] | None = tuple(HOME_POSE.tolist())
    """Where every episode starts (the simulator resets the arm there); ``None`` skips the check."""
    home_tolerance_deg: float = 3.0
    max_joint_step_deg: float = 40.0
    """Largest change of an arm joint between two frames. The expert moves a joint at most ~130 deg/s
    and the simulated arm catches up at most 0.2 s per frame, so a bigger jump is a scene laid out
    anew mid-episode (the arm teleported home), not motion."""
    closed_below: float = 10.0
    """A gripper target below this closes the jaws."""
    holding_above: float = 8.0
    """A closing gripper that measures more is blocked by an object: ~17 on a 2.5 cm cube, ~0 on nothing."""
    released_above: float = 30.0
    """A gripper that measures more after holding has let go (the expert opens it to 40)."""
    min_hold_frames: int = 5
    rest_frames: int = 5
    """The episode's last frames, in which the arm must be still: the demonstration has ended."""
    rest_tolerance_deg: float = 1.0
    duplicate_tolerance_deg: float = 0.5
    """Two episodes whose arm targets at the grasp agree this closely picked the same cube spot."""


@dataclass
class EpisodeCheck:
    """Outcome of every check on one episode: ``results[check] = (passed, detail)``."""

    episode_index: int
    results: dict[str, tuple[bool, str]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(passed for passed, _ in self.results.values())

    def failed(self) -> list[str]:
        return [name for name, (passed, _) in self.results.items() if not passed]


@dataclass
class ValidationReport:
    """Checks of the sampled episodes; ``print(report)`` shows a pass/fail table."""

    episodes: list[EpisodeCheck]

    @property
    def ok(self) -> bool:
        return all(episode.ok for episode in self.episodes)

    def failed_episodes(self) -> dict[int, list[str]]:
        return {episode.episode_index: episode.failed() for episode in self.episodes if not episode.ok}

    def __str__(self) -> str:
        checks = list(self.episodes[0].results) if self.episodes else []
        lines = ["episode  " + "  ".join(f"{name:<12}" for name in checks)]
        for episode in self.episodes:
            marks = ("pass" if passed else "FAIL" for passed, _ in episode.results.values())
            lines.append(f"{episode.episode_index:>7}  " + "  ".join(f"{mark:<12}" for mark in marks))
        for episode in self.episodes:
            for name in episode.failed():
                lines.append(f"episode {episode.episode_index}: {name}: {episode.results[name][1]}")
        lines.append("all checks passed" if self.ok else f"{len(self.failed_episodes())} episode(s) failed")
        return "\n".join(lines)


def check_images(dataset: LeRobotDataset, episode_index: int, timestamps: np.ndarray) -> tuple[bool, str]:
    """Decode the first and last frame of each camera and compare with the declared shape.

    A video that ends before the episode's last row (an encoder that dropped frames under load)
    cannot decode the last timestamp: that is reported as a failed check, not raised.
    """
    wrong = []
    for camera in camera_names(dataset):
        expected = tuple(dataset.features[CAMERA_PREFIX + camera]["shape"])
        try:
            decoded = decode_camera(dataset, episode_index, camera, timestamps[[0, -1]])
        except (IndexError, ValueError, RuntimeError) as error:
            wrong.append(f"{camera} video does not cover the episode's {len(timestamps)} rows ({error}); "
                         f"frames were lost while encoding: re-record this episode")
            continue
        if decoded.shape[1:] != expected:
            wrong.append(f"{camera} {decoded.shape[1:]} != {expected}")
    return not wrong, "; ".join(wrong) or "shapes match the features"


def decoded_frame_times(video: Path, start_s: float, end_s: float, fps: int) -> np.ndarray:
    """Times (s, from ``start_s``) of every frame the video holds in ``[start_s, end_s)``, by decoding them.

    In v3 many episodes share one video file, so decoding starts at the keyframe before
    ``start_s``. A frame belongs to the episode when its time is within half a frame of the span.
    """
    half_frame = 0.5 / fps
    times = []
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        container.seek(int(start_s / stream.time_base), stream=stream)  # the keyframe at or before
        for frame in container.decode(stream):
            if frame.time >= end_s - half_frame:
                break
            if frame.time >= start_s - half_frame:
                times.append(frame.time - start_s)
    return np.asarray(times)


def check_video_frames(dataset: LeRobotDataset, episode_index: int, timestamps: np.ndarray) -> tuple[bool, str]:
    """Decode every frame of each camera's video for the episode: there must be one per row, at its time.

    A streaming encoder that dropped a frame under load leaves a video one frame short; from then
    on every frame is paired with the wrong row, which no shape check notices.
    """
    episode = dataset.meta.episodes[episode_index]
    problems = []
    for camera in camera_names(dataset):
        key = CAMERA_PREFIX + camera
        video = dataset.root / dataset.meta.get_video_file_path(episode_index, key)
        try:
            times = decoded_frame_times(video, episode[f"videos/{key}/from_timestamp"],
                                        episode[f"videos/{key}/to_timestamp"], dataset.fps)
        except (av.FFmpegError, OSError) as error:
            problems.append(f"episode {episode_index}: the {camera} video {video} cannot be decoded ({error})")
            continue
        if len(times) != len(timestamps):
            problems.append(f"episode {episode_index}: the {camera} video has {len(times)} frames for "
                            f"{len(timestamps)} rows; frames were lost while encoding: re-record this episode")
            continue
        offset = float(np.max(np.abs(times - timestamps))) if len(times) else 0.0
        if offset > dataset.tolerance_s:
            problems.append(f"episode {episode_index}: {camera} frames are up to {offset:.4f} s from their rows' "
                            f"timestamps (tolerance {dataset.tolerance_s} s): re-record this episode")
    return not problems, "; ".join(problems) or f"{len(timestamps)} frames per camera, one per row"


def check_finite(frames: dict) -> tuple[bool, str]:
    bad = {key: int((~np.isfinite(frames[key])).sum()) for key in ("state", "action")}
    bad = {key: count for key, count in bad.items() if count}
    return not bad, ", ".join(f"{count} NaN/inf in {key}" for key, count in bad.items()) or "all finite"


def tracking_error(state: np.ndarray, action: np.ndarray, lag: int) -> np.ndarray:
    """Median of |action[t] − state[t + lag]| for each joint; NaNs are left to the finite check."""
    return np.nanmedian(np.abs(action[: len(action) - lag] - state[lag:]), axis=0)


def check_tracking(
    frames: dict, joint_names: list[str], config: ValidationConfig
) -> tuple[bool, str]:
    """Actions are position targets, so the state should reach them a few frames later.

    A large gap at every lag means the action column does not belong to this state column
    (swapped joints, another episode's actions, units in ticks instead of degrees).
    """
    tracked = [i for i, name in enumerate(joint_names) if name not in config.untracked_joints]
    state, action = frames["state"][:, tracked], frames["action"][:, tracked]
    lags = range(1, min(config.max_lag_frames, len(state) - 1) + 1)
    worst_by_lag = {lag: float(np.max(tracking_error(state, action, lag))) for lag in lags}
    if not worst_by_lag:
        return False, "episode too short to compare actions with later states"
    lag = min(worst_by_lag, key=worst_by_lag.get)
    error = worst_by_lag[lag]
    detail = f"worst joint median error {error:.2f} deg at lag {lag} (tolerance {config.tracking_tolerance_deg})"
    return error < config.tracking_tolerance_deg, detail


def check_length(n_frames: int, fps: int, config: ValidationConfig) -> tuple[bool, str]:
    seconds = n_frames / fps
    passed = config.min_seconds <= seconds <= config.max_seconds
    return passed, f"{seconds:.1f} s (allowed {config.min_seconds}–{config.max_seconds} s)"


def check_task(dataset: LeRobotDataset, task_indices: np.ndarray) -> tuple[bool, str]:
    task_by_index = {int(index): task for task, index in dataset.meta.tasks["task_index"].items()}
    tasks = {task_by_index.get(int(index), "") for index in np.unique(task_indices)}
    if any(not task.strip() for task in tasks):
        return False, "a frame has no task string"
    return True, " | ".join(sorted(tasks))


GRIPPER = "gripper.pos"


def arm_columns(joint_names: list[str]) -> list[int]:
    """Indices of the joints that move the arm (all but the gripper)."""
    return [i for i, name in enumerate(joint_names) if name != GRIPPER]


def check_starts_home(frames: dict, config: ValidationConfig) -> tuple[bool, str]:
    """Each demonstration starts from the home pose; one that does not continues an earlier one."""
    if config.home_pose is None:
        return True, "not checked (home_pose=None)"
    offset = float(np.max(np.abs(frames["state"][0] - np.asarray(config.home_pose))))
    detail = f"first frame {offset:.1f} deg from the home pose (tolerance {config.home_tolerance_deg})"
    return offset <= config.home_tolerance_deg, detail


def check_continuity(frames: dict, joint_names: list[str], config: ValidationConfig) -> tuple[bool, str]:
    """No arm joint jumps further between two frames than the arm can move: the scene stayed the same."""
    steps = np.abs(np.diff(frames["state"][:, arm_columns(joint_names)], axis=0))
    if not np.any(np.isfinite(steps)):
        return True, "too short to compare frames"
    frame = int(np.nanargmax(np.nanmax(steps, axis=1)))
    jump = float(np.nanmax(steps))
    detail = f"largest joint step {jump:.1f} deg (frame {frame} to {frame + 1}; limit {config.max_joint_step_deg})"
    if jump > config.max_joint_step_deg:
        detail += ": the arm was teleported, as when the scene is laid out anew mid-episode"
    return jump <= config.max_joint_step_deg, detail


def holding_frames(frames: dict, joint_names: list[str], config: ValidationConfig) -> np.ndarray:
    """Frames in which the gripper is told to close but an object keeps its jaws apart."""
    gripper = joint_names.index(GRIPPER)
    closing = frames["action"][:, gripper] < config.closed_below
    return np.flatnonzero(closing & (frames["state"][:, gripper] > config.holding_above))


def check_task_done(frames: dict, joint_names: list[str], config: ValidationConfig) -> tuple[bool, str]:
    """The gripper held an object, let go of it, and the arm is still at the end: the demo finished.

    An episode cut mid-task ends holding the cube, or with the arm still moving.
    """
    if GRIPPER not in joint_names:
        return True, f"not checked (no {GRIPPER} joint)"
    held = holding_frames(frames, joint_names, config)
    if len(held) < config.min_hold_frames:
        return False, f"the gripper never closed on an object ({len(held)} frames, need {config.min_hold_frames})"
    after = frames["state"][held[-1] + 1 :, joint_names.index(GRIPPER)]
    if not np.any(after > config.released_above):
        return False, "the gripper still holds the object at the end: the episode stopped mid-task"
    tail = frames["state"][-config.rest_frames :, arm_columns(joint_names)]
    motion = float(np.max(np.ptp(tail, axis=0)))
    if motion > config.rest_tolerance_deg:
        return False, f"the arm still moves at the end ({motion:.1f} deg over the last {config.rest_frames} frames)"
    return True, f"held for {len(held)} frames, released, at rest ({motion:.2f} deg)"


def grasp_signatures(dataset: LeRobotDataset, config: ValidationConfig) -> dict[int, np.ndarray]:
    """The arm targets at the first holding frame of every episode that has one.

    They encode where the cube was; a repeated scene (a resumed recording that restarted the
    scene seeds) repeats them exactly, whatever the timing of the loop.
    """
    joint_names = dataset.features[ACTION]["names"]
    if GRIPPER not in joint_names:
        return {}
    rows = dataset.hf_dataset.with_format("numpy", columns=[STATE, ACTION])[:]
    signatures = {}
    for index in range(dataset.meta.total_episodes):
        span = _frame_range(dataset, index)
        frames = {"state": rows[STATE][span.start : span.stop], "action": rows[ACTION][span.start : span.stop]}
        held = holding_frames(frames, joint_names, config)
        if len(held):
            signatures[index] = frames["action"][held[0], arm_columns(joint_names)]
    return signatures


def check_distinct(
    episode_index: int, signatures: dict[int, np.ndarray], config: ValidationConfig
) -> tuple[bool, str]:
    """An episode must not repeat an earlier one's scene: copies add nothing and skew the split."""
    mine = signatures.get(episode_index)
    if mine is None:
        return True, "no grasp to compare"
    earlier = [other for other, signature in signatures.items()
               if other < episode_index and np.max(np.abs(signature - mine)) <= config.duplicate_tolerance_deg]
    if earlier:
        return False, f"repeats episode {earlier[0]} (same grasp pose): the same scene was recorded twice"
    return True, "no earlier episode has the same grasp"


def check_episode(
    dataset: LeRobotDataset, episode_index: int, config: ValidationConfig,
    signatures: dict[int, np.ndarray] | None = None,
) -> EpisodeCheck:
    """Run every check on one episode (``signatures``: :func:`grasp_signatures`, computed if absent)."""
    frames = episode_frames(dataset, episode_index)
    joint_names = dataset.features[ACTION]["names"]
    signatures = grasp_signatures(dataset, config) if signatures is None else signatures
    check = EpisodeCheck(episode_index)
    check.results["images"] = check_images(dataset, episode_index, frames["timestamp"])
    check.results["video_frames"] = check_video_frames(dataset, episode_index, frames["timestamp"])
    check.results["finite"] = check_finite(frames)
    check.results["tracking"] = check_tracking(frames, joint_names, config)
    check.results["length"] = check_length(len(frames["state"]), dataset.fps, config)
    check.results["task"] = check_task(dataset, frames["task_index"])
    check.results["starts_home"] = check_starts_home(frames, config)
    check.results["continuity"] = check_continuity(frames, joint_names, config)
    check.results["task_done"] = check_task_done(frames, joint_names, config)
    check.results["distinct"] = check_distinct(episode_index, signatures, config)
    return check


def validate_episodes(
    dataset: LeRobotDataset, n: int = 10, seed: int = 0, config: ValidationConfig | None = None
) -> ValidationReport:
    """Check ``n`` randomly chosen episodes (all of them when the dataset has fewer).

    A sample keeps the check fast on large datasets while still catching systematic problems
    (a wrong camera resolution, a miscalibrated joint) that affect every episode. Duplicates are
    looked for among all episodes, from the joint columns alone.
    """
    config = config or ValidationConfig()
    total = dataset.meta.total_episodes
    chosen = np.random.default_rng(seed).choice(total, size=min(n, total), replace=False)
    signatures = grasp_signatures(dataset, config)
    return ValidationReport([check_episode(dataset, int(index), config, signatures) for index in sorted(chosen)])
