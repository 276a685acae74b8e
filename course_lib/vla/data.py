"""Frames for a VLA: every dataset's camera decoded once, resized, and kept in memory.

A VLA training step on two CPU cores takes tens of milliseconds; decoding a video frame takes
several. Reading samples through ``LeRobotDataset[i]`` would make the decoder the bottleneck, so
:func:`load_frames` decodes each dataset's front camera **once**, resizes it to the model's input
size with :func:`resize_frames` (the same function the rollout policy uses, so training and
inference see identical pixels) and stores the result as ``.npy`` files. A second run loads those
in seconds; a dataset that grew gets a new cache key and is decoded again.

Several datasets (one per pretraining task) are stacked into one :class:`VLAFrames` with global
episode ids, so the split, the statistics and the action chunks work across all of them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from course_lib.datasets import ACTION, CAMERA_PREFIX, STATE

RESIZE_CHUNK = 512
"""Frames resized at once: bounds the float copy (512 × 96 × 128 × 3 × 4 bytes ≈ 75 MB)."""
ARRAY_NAMES = ("images", "states", "actions", "episode", "frame", "cube_xy")
CACHE_VERSION = "2"
"""Part of the cache key: bumped when the cached arrays change (2: the target cube's position)."""
ENVIRONMENT_STATE = "observation.environment_state"
DIMENSIONS = 6
"""SO-100: five body joints and the gripper, in the state and in the action."""


@dataclass
class VLAFrames:
    """All training frames of one or more datasets, as flat arrays of equal length ``N``.

    Instructions are stored once per episode (``tasks[episode[i]]`` is frame ``i``'s), not once
    per frame: 60 k copies of the same sentence would be wasted memory.
    """

    images: np.ndarray
    """(N, S, S, 3) uint8, already at the model's input size."""
    states: np.ndarray
    """(N, 6) float32, LeRobot units (degrees; gripper 0–100)."""
    actions: np.ndarray
    """(N, 6) float32, the joint targets recorded at each frame."""
    episode: np.ndarray
    """(N,) int64, a global episode id, unique across the stacked datasets."""
    frame: np.ndarray
    """(N,) int64, the frame's position within its episode."""
    tasks: list[str]
    """The instruction of each global episode."""
    cube_xy: np.ndarray | None = None
    """(N, 2) float32, the task cube's table position (metres) when the dataset stores it (simulator
    datasets recorded with ``privileged_state``), else NaN: labels for the base's "where is" questions."""

    def __post_init__(self) -> None:
        if self.cube_xy is None:
            self.cube_xy = np.full((len(self.states), 2), np.nan, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.states)

    def instructions(self, indices: np.ndarray) -> list[str]:
        """The instruction of each frame in ``indices``."""
        return [self.tasks[episode] for episode in self.episode[indices]]

    @property
    def n_episodes(self) -> int:
        return len(self.tasks)


# ── Images ──────────────────────────────────────────────────────────────────────────────────


def frame_problem(images: np.ndarray) -> str | None:
    """What is wrong with a batch of camera frames, and how to fix it; None for ``(N, H, W, 3)`` uint8.

    Each malformed kind gets its own fix: telling a learner with float or channels-first frames to
    "resize" them would send them to a function that refuses them too.
    """
    images = np.asarray(images)
    if np.issubdtype(images.dtype, np.floating) and not np.isfinite(images).all():
        return "the frames hold NaN or inf pixels: the camera frame is broken; check the camera before acting on it."
    if images.ndim == 3 and images.shape[-1] == 3:
        return f"got one frame {images.shape}, not a batch: pass frames[None] (shape (1, H, W, 3))."
    if images.ndim == 3 or (images.ndim == 4 and images.shape[-1] == 1):
        return f"got grayscale frames {images.shape}: repeat them to 3 channels (np.repeat(frames[..., None], 3, -1))."
    if images.ndim == 4 and images.shape[1] == 3 and images.shape[-1] != 3:
        return f"got channels-first frames {images.shape}: transpose them to (N, H, W, 3) with frames.transpose(0, 2, 3, 1)."
    if images.ndim != 4 or images.shape[-1] != 3:
        return f"frames must be (N, H, W, 3), got shape {images.shape}."
    if np.issubdtype(images.dtype, np.floating):
        return ("got float frames: convert them to uint8 0-255, e.g. (frames * 255).round().astype(np.uint8) for "
                "values in [0, 1].")
    if images.dtype == np.uint16:
        return "got 16-bit frames: scale them to 8 bits with (frames >> 8).astype(np.uint8)."
    if images.dtype != np.uint8:
        return f"frames must be uint8, got {images.dtype}: convert them with frames.astype(np.uint8) if they lie in 0-255."
    return None


ImageSize = int | tuple[int, int]
"""A model's input image: ``(height, width)``, or one number for a square."""


def frame_shape(size: ImageSize) -> tuple[int, int]:
    """``(height, width)`` of an :data:`ImageSize`."""
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def resize_frames(images: np.ndarray, size: ImageSize) -> np.ndarray:
    """Resize ``(N, H, W, 3)`` uint8 frames to ``size`` (``(height, width)``, or one number for a square), antialiased.

    Training and the rollout policy both call this, so the model sees the same pixels in the
    simulator as in its dataset. Antialiasing matters when shrinking: without it thin edges (the
    cube's outline) alias into different pixels depending on where they fall. A model with square inputs
    sees the sim's 96 × 128 frames squeezed to a square, the same way every time.
    """
    import torch
    import torch.nn.functional as F

    problem = frame_problem(images)
    if problem:
        raise ValueError(f"resize_frames: {problem}")
    height, width = frame_shape(size)
    if images.shape[1:3] == (height, width):
        return np.ascontiguousarray(images)
    resized = np.empty((len(images), height, width, 3), dtype=np.uint8)
    for start in range(0, len(images), RESIZE_CHUNK):
        chunk = torch.from_numpy(np.ascontiguousarray(images[start:start + RESIZE_CHUNK]))
        chunk = chunk.permute(0, 3, 1, 2).float()
        out = F.interpolate(chunk, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
        resized[start:start + RESIZE_CHUNK] = out.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return resized


# ── Loading and caching ─────────────────────────────────────────────────────────────────────


def dataset_identity(root: Path, image_size: ImageSize, camera: str) -> str:
    """A key that changes when the dataset does: its path, its metadata and the requested frames.

    ``meta/info.json`` holds the episode and frame counts; the episode parquet files hold each
    episode's length and video offsets. Recording more episodes changes both, so the cache of a
    grown dataset is never reused.
    """
    height, width = frame_shape(image_size)
    size_key = str(height) if height == width else f"{height}x{width}"  # a square's key as before non-square frames
    digest = hashlib.sha256(f"{Path(root).resolve()}|{size_key}|{camera}|{CACHE_VERSION}".encode())
    digest.update((root / "meta/info.json").read_bytes())
    for path in sorted((root / "meta/episodes").rglob("*.parquet")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def check_dataset(dataset, camera: str) -> None:
    """Refuse a dataset the VLA cannot read: no such camera, or not six joints."""
    key = CAMERA_PREFIX + camera
    if key not in dataset.meta.camera_keys:
        cameras = [name.removeprefix(CAMERA_PREFIX) for name in dataset.meta.camera_keys]
        raise ValueError(
            f"The dataset at {dataset.root} has no camera {camera!r} (it has {cameras}). Pass camera= one of "
            "those, or record the dataset with that camera.")
    for name in (STATE, ACTION):
        shape = tuple(dataset.meta.features[name]["shape"])
        if shape != (DIMENSIONS,):
            raise ValueError(
                f"{name} in {dataset.root} has shape {shape}; the course's VLA expects {DIMENSIONS} values "
                "(SO-100: 5 joints + gripper). Record with the so100 follower, or adapt the tokenizers.")


def decode_dataset(root: Path, image_size: ImageSize, camera: str, progress: bool) -> tuple[dict, list[str]]:
    """Every episode of one dataset: camera frames resized as they are decoded, plus its columns."""
    from tqdm.auto import tqdm

    from course_lib.datasets import episode_frames, episode_tasks, load_local_dataset

    dataset = load_local_dataset(root)
    check_dataset(dataset, camera)
    tasks = episode_tasks(dataset)
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ARRAY_NAMES}
    for episode in tqdm(range(dataset.num_episodes), desc=f"decode {Path(root).name}", disable=not progress):
        columns = episode_frames(dataset, episode, cameras=(camera,))
        n = len(columns["state"])
        parts["images"].append(resize_frames(columns["images"][camera], image_size))
        parts["states"].append(np.asarray(columns["state"], dtype=np.float32))
        parts["actions"].append(np.asarray(columns["action"], dtype=np.float32))
        parts["episode"].append(np.full(n, episode, dtype=np.int64))
        parts["frame"].append(np.arange(n, dtype=np.int64))
        parts["cube_xy"].append(cube_positions(dataset, episode, n))
    arrays = {name: np.concatenate(values) for name, values in parts.items()}
    return arrays, [tasks[episode] for episode in range(dataset.num_episodes)]


def cube_positions(dataset, episode: int, n_frames: int) -> np.ndarray:
    """(n, 2) x, y of the task cube from ``observation.environment_state``, or NaN if not recorded."""
    if ENVIRONMENT_STATE not in dataset.meta.features:
        return np.full((n_frames, 2), np.nan, dtype=np.float32)
    from course_lib.datasets import _frame_range

    rows = dataset.hf_dataset.select(_frame_range(dataset, episode)).with_format("numpy")[:]
    return np.asarray(rows[ENVIRONMENT_STATE][:, :2], dtype=np.float32)


def save_cache(folder: Path, arrays: dict, tasks: list[str]) -> None:
    """Write the arrays into a temporary folder, then rename: an interrupted write leaves no half cache."""
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    for name, values in arrays.items():
        np.save(partial / f"{name}.npy", values)
    (partial / "tasks.json").write_text(json.dumps(tasks))
    shutil.rmtree(folder, ignore_errors=True)
    partial.rename(folder)


def load_cache(folder: Path) -> tuple[dict, list[str]]:
    arrays = {name: np.load(folder / f"{name}.npy") for name in ARRAY_NAMES}
    return arrays, json.loads((folder / "tasks.json").read_text())


def load_dataset_frames(
    root: Path, image_size: ImageSize, camera: str, cache_dir: Path | None, progress: bool
) -> tuple[dict, list[str]]:
    """One dataset's arrays, from the cache when its identity matches, else decoded (and cached)."""
    root = Path(root)
    if not (root / "meta/info.json").is_file():
        from course_lib.datasets import load_local_dataset

        load_local_dataset(root)  # raises the course's error naming what is missing
    if cache_dir is None:
        return decode_dataset(root, image_size, camera, progress)
    folder = Path(cache_dir) / f"{root.name}-{dataset_identity(root, image_size, camera)}"
    if (folder / "tasks.json").is_file():
        return load_cache(folder)
    arrays, tasks = decode_dataset(root, image_size, camera, progress)
    save_cache(folder, arrays, tasks)
    return arrays, tasks


def load_frames(
    roots: list[Path], image_size: ImageSize, camera: str = "front", cache_dir: Path | None = None, progress: bool = True
) -> VLAFrames:
    """Decode (or load from ``cache_dir``) every dataset in ``roots`` and stack them into one :class:`VLAFrames`.

    Episode ids are made global: the second dataset's episodes follow the first one's.
    """
    if not roots:
        raise ValueError("load_frames needs at least one dataset folder.")
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ARRAY_NAMES}
    tasks: list[str] = []
    for root in roots:
        arrays, dataset_tasks = load_dataset_frames(root, image_size, camera, cache_dir, progress)
        arrays["episode"] = arrays["episode"] + len(tasks)
        for name in ARRAY_NAMES:
            parts[name].append(arrays[name])
        tasks += dataset_tasks
    stacked = {name: np.concatenate(values) for name, values in parts.items()}
    return VLAFrames(**stacked, tasks=tasks)


# ── Targets, split, statistics ──────────────────────────────────────────────────────────────


def chunk_indices(frames: VLAFrames, chunk_size: int) -> np.ndarray:
    """(N, chunk_size) frame indices of the next ``chunk_size`` actions, stopping at the episode's last frame."""
    episode_ids = frames.episode
    boundaries = np.flatnonzero(np.diff(episode_ids)) + 1
    episode_end = np.empty(len(frames), dtype=np.int64)
    for start, end in zip(np.r_[0, boundaries], np.r_[boundaries, len(frames)]):
        episode_end[start:end] = end - 1
    ahead = np.arange(len(frames))[:, None] + np.arange(chunk_size)[None, :]
    return np.minimum(ahead, episode_end[:, None])


def action_chunks(frames: VLAFrames, chunk_size: int) -> np.ndarray:
    """(N, chunk_size, 6): the action at each frame and the ones after it, within the same episode.

    Past the episode's end the last action is repeated: the robot holds its final pose, which
    is what it should learn to do once the task is done.
    """
    return frames.actions[chunk_indices(frames, chunk_size)]


def validation_count(n_episodes: int, val_fraction: float) -> int:
    """About ``val_fraction`` of a task's episodes, at least one, never all of them."""
    return min(max(1, round(n_episodes * val_fraction)), n_episodes - 1)


def split_by_episode(frames: VLAFrames, val_fraction: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train frame indices, validation frame indices), split by whole episodes, per task.

    Neighbouring frames are nearly identical, so a frame-level split would validate on what was
    trained on. Each task with at least two episodes gives validation at least one of them; a
    task with one episode stays in training.
    """
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be between 0 and 1, got {val_fraction}.")
    by_task: dict[str, list[int]] = {}
    for episode, task in enumerate(frames.tasks):
        by_task.setdefault(task, []).append(episode)
    rng = np.random.default_rng(seed)
    val_episodes: list[int] = []
    for task in sorted(by_task):
        episodes = by_task[task]
        if len(episodes) >= 2:
            val_episodes += rng.permutation(episodes)[:validation_count(len(episodes), val_fraction)].tolist()
    is_val = np.isin(frames.episode, val_episodes)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def dataset_stats(frames: VLAFrames, indices: np.ndarray | None = None) -> dict[str, dict[str, list[float]]]:
    """1st and 99th percentiles of actions and states (over ``indices``, default all frames).

    OpenVLA's BOUNDS_Q99 normalisation maps [q01, q99] to [-1, 1]: quantiles, not min/max, so
    one outlier frame does not stretch every bin.
    """
    chosen = slice(None) if indices is None else indices
    return {
        name: {"q01": np.quantile(values[chosen], 0.01, axis=0).tolist(),
               "q99": np.quantile(values[chosen], 0.99, axis=0).tolist()}
        for name, values in (("action", frames.actions), ("state", frames.states))
    }
