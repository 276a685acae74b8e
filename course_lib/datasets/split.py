"""The train/validation split by episode, stratified by task, saved next to the dataset.

Frames of one episode are nearly alike, so a split by frame would validate on what the policy
trained on; a split by episode does not. Saved once, it is shared by every run on the dataset.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

from course_lib.datasets.episodes import episode_tasks
from course_lib.datasets.loading import RECORD_AGAIN_HINT


SPLIT_FILENAME = "course_split.json"


@dataclass(frozen=True)
class Split:
    """Episode indices for training and validation; frames of one episode never cross over."""

    train: list[int]
    val: list[int]
    val_fraction: float
    seed: int


def _validation_count(n_episodes: int, val_fraction: float) -> int:
    """About ``val_fraction`` of a task's episodes, at least one, never all of them."""
    return min(max(1, round(n_episodes * val_fraction)), n_episodes - 1)


def split_episodes(dataset: LeRobotDataset, val_fraction: float = 0.1, seed: int = 0) -> Split:
    """Split by episode and per task, so every task is seen in both training and validation.

    Splitting frames at random would put near-identical neighbouring frames on both sides and
    make the validation loss meaningless; splitting episodes without looking at tasks can leave
    a task out of validation entirely.
    """
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be between 0 and 1, got {val_fraction}.")
    by_task: dict[str, list[int]] = {}
    for episode, task in episode_tasks(dataset).items():
        by_task.setdefault(task, []).append(episode)
    if not by_task:
        raise ValueError(f"{dataset.root} has no episodes to split. {RECORD_AGAIN_HINT}")
    too_small = {task: episodes for task, episodes in by_task.items() if len(episodes) < 2}
    if too_small:
        names = ", ".join(f"{task!r} ({len(episodes)} episode)" for task, episodes in too_small.items())
        raise ValueError(
            f"Cannot put every task in both splits: {names}. Record at least 2 episodes per task "
            "(about 10 gives a useful validation set)."
        )
    rng = np.random.default_rng(seed)
    train, val = [], []
    for task in sorted(by_task):
        shuffled = rng.permutation(by_task[task]).tolist()
        n_val = _validation_count(len(shuffled), val_fraction)
        val += shuffled[:n_val]
        train += shuffled[n_val:]
    return Split(train=sorted(train), val=sorted(val), val_fraction=val_fraction, seed=seed)


def split_path(dataset: LeRobotDataset) -> Path:
    """Where the course keeps the split: next to the dataset, so training finds the same one."""
    return Path(dataset.root) / SPLIT_FILENAME


def save_split(split: Split, path: Path) -> None:
    Path(path).write_text(json.dumps(asdict(split), indent=2))


def load_split(path: Path) -> Split:
    return Split(**json.loads(Path(path).read_text()))
