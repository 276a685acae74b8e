"""Normalization statistics: the numbers training and deployment must share.

A policy normalises its inputs with the dataset's statistics; a robot that runs it with others
sees inputs it was never trained on. They are saved next to the dataset so both sides read the
same file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.compute_stats import get_feature_stats

from course_lib.datasets.loading import ACTION, STATE


STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")
STATS_FILENAME = "course_stats.json"


def _recompute_stats(dataset: LeRobotDataset, key: str) -> dict[str, np.ndarray]:
    """Statistics of one column over every frame, with the function LeRobot's recorder uses."""
    column = dataset.hf_dataset.with_format("numpy")[key][:]
    return get_feature_stats(np.asarray(column), axis=0, keepdims=False)


def normalization_stats(dataset: LeRobotDataset) -> dict[str, dict[str, np.ndarray]]:
    """mean/std/min/max/q01/q99 of the state and the action, one value per joint.

    The recorder already stores these in ``meta/stats.json`` (``dataset.meta.stats``), and LeRobot's
    own policies normalize with exactly those numbers, so we reuse them and only recompute when a
    dataset lacks them. The stored q01/q99 are per-episode percentiles averaged by LeRobot, close
    to (not exactly) the percentiles of all frames. Keep the result with the model: deployment
    must undo the same scaling.
    """
    stored = dataset.meta.stats or {}
    stats = {}
    for key in (STATE, ACTION):
        source = stored[key] if key in stored else _recompute_stats(dataset, key)
        stats[key] = {name: np.asarray(source[name], dtype=np.float64) for name in STAT_NAMES}
    return stats


def stats_path(dataset: LeRobotDataset) -> Path:
    """Where the course keeps the statistics: next to the dataset it describes."""
    return Path(dataset.root) / STATS_FILENAME


def save_stats(stats: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """Write statistics as readable JSON (lists of floats per joint)."""
    serializable = {key: {name: np.asarray(value).tolist() for name, value in group.items()}
                    for key, group in stats.items()}
    Path(path).write_text(json.dumps(serializable, indent=2))


def load_stats(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Read statistics written by :func:`save_stats` back into numpy arrays."""
    raw = json.loads(Path(path).read_text())
    return {key: {name: np.asarray(value) for name, value in group.items()} for key, group in raw.items()}
