"""The ``lerobot-record`` command a learner types, for the simulator or (``COURSE_HARDWARE=1``) the real arms.

Only the ``--robot.*``/``--teleop.*`` flags differ between the two, which is the point: the
simulator teaches exactly the hardware workflow.
"""

from __future__ import annotations

import json
from pathlib import Path

from course_lib import hardware
from course_lib.config import CourseConfig
from course_lib.teleoperators.sim_leaders import MIN_EPISODE_TIME_S


def robot_and_leader_flags(course: CourseConfig, cameras: tuple[str, ...], height: int, width: int) -> list[str]:
    """The ``--robot.*``/``--teleop.*`` flags: the simulator, or the real arms when ``COURSE_HARDWARE=1``.

    Everything else in a ``lerobot-record`` command is the same for both, which is the point.
    """
    if course.hardware:
        return [*hardware.follower_flags(course, cameras, height, width), *hardware.leader_flags(course)]
    specs = ", ".join(f"{name}: {{type: so100_sim_camera, width: {width}, height: {height}}}" for name in cameras)
    return ["--robot.type=so100_sim", f"--robot.cameras={{{specs}}}", "--teleop.type=so100_expert_leader"]


def recorded_episodes(root: Path) -> int:
    """Episodes a dataset to be resumed already holds, from its metadata alone."""
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise FileNotFoundError(f"resume=True, but there is no dataset at {root} to resume: record it with "
                                f"resume=False first, or check the root")
    return int(json.loads(info.read_text())["total_episodes"])


def simulator_flags(course: CourseConfig, root: Path, episode_time_s: float, resume: bool) -> list[str]:
    """The scene seed, and the episode time the expert leader must fit its demonstration into."""
    if episode_time_s < MIN_EPISODE_TIME_S:
        raise ValueError(f"episode_time_s={episode_time_s} is too short for the expert's whole pick-and-place: "
                         f"use at least {MIN_EPISODE_TIME_S} s")
    recorded = recorded_episodes(Path(root)) if resume else 0
    return [f"--robot.seed={course.seed + recorded}", f"--teleop.episode_time_s={episode_time_s}"]


def lerobot_record_command(course: CourseConfig, root: Path, repo_id: str, task: str, num_episodes: int,
                           episode_time_s: float = 12.0, reset_time_s: float = 2.0,
                           cameras: tuple[str, ...] = ("front", "wrist"), image_height: int = 480,
                           image_width: int = 640, resume: bool = False) -> list[str]:
    """The ``lerobot-record`` command a learner types, for the simulator or (``COURSE_HARDWARE=1``) the arm.

    In the simulator, scene ``k`` of the command is seeded with ``course.seed + k``, counting the
    episodes a resumed dataset already holds: a resumed recording continues with new scenes.
    """
    if not task.strip():
        raise ValueError("a task string is required (e.g. 'pick the red cube and place it in the bin'): "
                         "policies conditioned on language learn nothing from an empty instruction")
    sim_flags = [] if course.hardware else simulator_flags(course, root, episode_time_s, resume)
    return [
        "lerobot-record", *robot_and_leader_flags(course, cameras, image_height, image_width), *sim_flags,
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", f"--dataset.single_task={task}",
        f"--dataset.num_episodes={num_episodes}",
        f"--dataset.episode_time_s={episode_time_s}", f"--dataset.reset_time_s={reset_time_s}",
        "--dataset.push_to_hub=false", "--dataset.no_stamp=true", "--dataset.streaming_encoding=true",
        "--display_data=false", "--play_sounds=false", f"--resume={str(resume).lower()}",
    ]
