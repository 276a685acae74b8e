"""A randomized recording's note of its ranges, and the check that keeps a dataset one kind of data.

A dataset's meaning includes how its episodes look: a policy trained on it, and a comparison with a plain
dataset, depend on it. So a randomized dataset keeps its :class:`~course_lib.sim.randomize.Randomization` in
``course_randomization.json`` at its root (beside the course's ``course_stats.json``), and a plain one keeps
no such file, exactly as every dataset recorded before. Resuming refuses to append episodes of another kind:
randomized ones to a plain dataset, other ranges, or any randomized episode to a real arm's dataset, whose
light and camera no recorder can draw (on a real arm, vary them by hand between demonstrations).
"""

from __future__ import annotations

import json
from pathlib import Path

from course_lib.record.config import RecordConfig
from course_lib.robots import SO100SimRobot
from course_lib.sim.randomize import Randomization

RANDOMIZATION_FILE = "course_randomization.json"


def recorded_randomization(root: Path) -> Randomization | None:
    """The ranges the dataset at ``root`` was recorded with; ``None`` for a plain dataset."""
    path = Path(root) / RANDOMIZATION_FILE
    return Randomization.from_json(json.loads(path.read_text())) if path.is_file() else None


def note_randomization(config: RecordConfig) -> None:
    """Write a new dataset's ranges next to it; a plain recording writes nothing."""
    if config.randomize is not None:
        (config.root / RANDOMIZATION_FILE).write_text(json.dumps(config.randomize.to_json(), indent=2))


def check_randomization(config: RecordConfig) -> None:
    """Refuse to add episodes to the existing dataset at ``config.root`` that would look unlike its own."""
    robot_type = json.loads((config.root / "meta" / "info.json").read_text()).get("robot_type")
    if config.randomize is not None and robot_type != SO100SimRobot.name:
        raise ValueError(f"randomize changes the simulator's scene, but the dataset at {config.root} holds "
                         f"{robot_type} episodes, not the simulator's ({SO100SimRobot.name}): record randomized "
                         "episodes into a new root, and on a real arm vary the light and camera by hand")
    recorded = recorded_randomization(config.root)
    if recorded != config.randomize:
        raise ValueError(f"the dataset at {config.root} was recorded with randomize={recorded}, and this recording "
                         f"asks for randomize={config.randomize}: pass the dataset's own setting to add to it, "
                         "or record into a new root")
