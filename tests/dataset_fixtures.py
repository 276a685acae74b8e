"""A tiny synthetic SO-100 dataset, recorded with LeRobot's own writer, for the inspect/prepare tests.

The features are what ``lerobot-record`` makes for ``so100_follower`` (built with the same
``hw_to_dataset_features``). The motion is physically sensible: actions are smooth joint targets in
degrees and the state follows them ``LAG_FRAMES`` frames later, as a position-controlled arm does.
``defects`` breaks chosen episodes to test that validation names the right check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from lerobot.utils.feature_utils import hw_to_dataset_features

JOINTS = [f"{motor}.pos" for motor in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")]
TASKS = ["pick the red cube and place it in the bin", "pick the blue cube and place it in the bin"]
IMAGE_SHAPE = (96, 128, 3)
FPS = 30
LAG_FRAMES = 2


def so100_features() -> dict:
    joints = {name: float for name in JOINTS}
    cameras = {"front": IMAGE_SHAPE, "wrist": IMAGE_SHAPE}
    return {
        **hw_to_dataset_features(joints, "action"),
        **hw_to_dataset_features({**joints, **cameras}, "observation"),
    }


def joint_targets(n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth reach-and-grasp-like targets: body joints swing a few tens of degrees, gripper 0–100."""
    t = np.arange(n_frames) / FPS
    phases = rng.uniform(0, 2 * np.pi, size=5)
    body = 25 * np.sin(2 * np.pi * 0.5 * t[:, None] + phases)
    gripper = 50 + 50 * np.sin(2 * np.pi * 0.3 * t)[:, None]
    return np.concatenate([body, gripper], axis=1).astype(np.float32)


def camera_frame(t: int, hue: int) -> np.ndarray:
    """A plain background with a bright square that moves with time, so frames differ."""
    image = np.full(IMAGE_SHAPE, (hue, 80, 255 - hue), dtype=np.uint8)
    x = 8 + 2 * t
    image[30:60, x : x + 30] = 255
    return image


def record_episode(
    dataset: LeRobotDataset, task: str, n_frames: int, rng: np.random.Generator, defect: str | None
) -> None:
    action = joint_targets(n_frames, rng)
    lagged = np.concatenate([np.repeat(action[:1], LAG_FRAMES, axis=0), action[:-LAG_FRAMES]])
    state = (lagged + rng.normal(0, 0.1, lagged.shape)).astype(np.float32)
    if defect == "nan_state":
        state[n_frames // 2, 1] = np.nan
    if defect == "wrong_action":
        action[:, 2] += 40.0  # an elbow target the arm never follows
    task = "" if defect == "no_task" else task
    hue = 200 if "red" in task else 40
    for t in range(n_frames):
        dataset.add_frame(
            {
                "observation.state": state[t],
                "action": action[t],
                "observation.images.front": camera_frame(t, hue),
                "observation.images.wrist": camera_frame(n_frames - 1 - t, hue),
                "task": task,
            }
        )
    dataset.save_episode(parallel_encoding=False)  # no worker processes: 2 cores, quieter


def make_synthetic_dataset(
    root: Path, episodes_per_task: int = 3, n_frames: int = 36, defects: dict[int, str] | None = None
) -> Path:
    """Record ``episodes_per_task`` episodes of each task (tasks alternate) and finalize.

    ``defects`` maps an episode index to ``"nan_state"``, ``"wrong_action"`` or ``"no_task"``.
    """
    defects = defects or {}
    rng = np.random.default_rng(0)
    dataset = LeRobotDataset.create(
        repo_id="course/synthetic", fps=FPS, features=so100_features(), root=root,
        robot_type="so100_follower", use_videos=True,
    )
    for episode in range(episodes_per_task * len(TASKS)):
        record_episode(dataset, TASKS[episode % len(TASKS)], n_frames, rng, defects.get(episode))
    dataset.finalize()
    return root


@pytest.fixture(scope="module")
def good_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("good") / "dataset")


@pytest.fixture(scope="module")
def good_dataset(good_root: Path) -> LeRobotDataset:
    return LeRobotDataset("course/synthetic", root=good_root)
