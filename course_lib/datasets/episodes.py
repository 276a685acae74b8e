"""What was recorded, and one episode's arrays: summaries, tasks, lengths, decoded camera frames.

Joint and action columns come straight from the parquet files; videos are only decoded when a
camera's frames are asked for, because decoding is the slow part.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.video_utils import decode_video_frames, get_safe_default_video_backend

from course_lib.datasets.loading import ACTION, CAMERA_PREFIX, STATE


def camera_names(dataset: LeRobotDataset) -> list[str]:
    """Camera names without the feature prefix: ``["front", "wrist"]``."""
    return [key.removeprefix(CAMERA_PREFIX) for key in dataset.meta.camera_keys]


def episode_tasks(dataset: LeRobotDataset) -> dict[int, str]:
    """The task of each episode (the first one, should an episode carry several)."""
    episodes = dataset.meta.episodes
    if episodes is None:  # a dataset created but never given an episode
        return {}
    return {int(index): tasks[0] for index, tasks in zip(episodes["episode_index"], episodes["tasks"])}


def episode_lengths(dataset: LeRobotDataset) -> np.ndarray:
    """Number of frames of each episode, in episode order, from the episode metadata."""
    return np.asarray(dataset.meta.episodes["length"], dtype=np.int64)


def summarize(dataset: LeRobotDataset) -> dict:
    """The numbers worth checking after a recording session, as a plain dictionary."""
    lengths = episode_lengths(dataset)
    features = {
        name: {"dtype": spec["dtype"], "shape": tuple(spec["shape"]), "names": spec.get("names")}
        for name, spec in dataset.features.items()
    }
    return {
        "root": str(dataset.root),
        "episodes": dataset.meta.total_episodes,
        "frames": dataset.meta.total_frames,
        "fps": dataset.fps,
        "seconds": float(lengths.sum() / dataset.fps),
        "episode_length_frames": {"min": int(lengths.min()), "max": int(lengths.max())},
        "features": features,
        "cameras": camera_names(dataset),
        "episodes_per_task": dict(Counter(episode_tasks(dataset).values())),
    }


def print_summary(dataset: LeRobotDataset) -> None:
    """Print :func:`summarize` as a short report for a notebook cell."""
    summary = summarize(dataset)
    lengths = summary["episode_length_frames"]
    print(f"Dataset {summary['root']}")
    print(
        f"  {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps "
        f"({summary['seconds']:.1f} s); episodes of {lengths['min']}–{lengths['max']} frames"
    )
    print("  Features:")
    for name, spec in summary["features"].items():
        print(f"    {name:<28} {spec['dtype']:<8} {spec['shape']}")
    print("  Tasks:")
    for task, count in summary["episodes_per_task"].items():
        print(f"    {count:>4} episodes  {task!r}")


def _frame_range(dataset: LeRobotDataset, episode_index: int) -> range:
    episode = dataset.meta.episodes[episode_index]
    return range(episode["dataset_from_index"], episode["dataset_to_index"])


def decode_camera(
    dataset: LeRobotDataset, episode_index: int, camera: str, timestamps: np.ndarray
) -> np.ndarray:
    """Decode the frames of one camera at the given episode timestamps, as ``(N, H, W, 3)`` uint8.

    In v3 many episodes share one video file, so the episode's own start time in that file is
    added to the timestamps before decoding.
    """
    key = CAMERA_PREFIX + camera
    start = dataset.meta.episodes[episode_index][f"videos/{key}/from_timestamp"]
    video = dataset.root / dataset.meta.get_video_file_path(episode_index, key)
    frames = decode_video_frames(
        video,
        [start + float(t) for t in timestamps],
        dataset.tolerance_s,
        get_safe_default_video_backend(),
        return_uint8=True,
    )
    return frames.permute(0, 2, 3, 1).numpy()


def episode_frames(
    dataset: LeRobotDataset, episode_index: int, cameras: tuple[str, ...] = ()
) -> dict:
    """State, action, timestamps and task indices of one episode as numpy arrays.

    The numbers come straight from the parquet columns, which is a thousand times cheaper than
    indexing the dataset frame by frame (each ``dataset[i]`` decodes video). Pass camera names,
    e.g. ``cameras=("front",)``, to also get ``frames["images"]["front"]``.
    """
    rows = dataset.hf_dataset.select(_frame_range(dataset, episode_index)).with_format("numpy")[:]
    frames = {
        "state": rows[STATE],
        "action": rows[ACTION],
        "timestamp": rows["timestamp"],
        "task_index": rows["task_index"],
    }
    if cameras:
        frames["images"] = {
            camera: decode_camera(dataset, episode_index, camera, frames["timestamp"])
            for camera in cameras
        }
    return frames
