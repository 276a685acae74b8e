"""The fast recorder: the scripted expert's episodes, checked, the failures thrown away, the rest saved.

Not paced by the wall clock, so the simulator runs as fast as the CPU allows. A small rate of
attempts is spoiled on purpose (the cube nudged after the expert planned its grasp, or the
gripper opened in mid-air), so the failure filter has real work to do, as with human
demonstrations. :func:`ensure_demonstrations` records only what a course dataset still lacks.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from tqdm.auto import tqdm

from course_lib.config import CourseConfig
from course_lib.record.config import ENVIRONMENT_STATE_NAMES, RecordConfig, RecordReport, course_record_config
from course_lib.record.randomized import check_randomization
from course_lib.record.saving import repair_interrupted_save, save_episode_safely
from course_lib.record.writer import add_frame, dataset_features, make_robot, open_dataset
from course_lib.robots import SO100SimRobot
from course_lib.sim import ScriptedExpert, task_for
from course_lib.sim.randomize import Randomization, look_for_episode
from course_lib.sim.scene import CUBE_HALF_SIZE, DEFAULT_CUBES
from course_lib.sim.units import GRIPPER_INDEX


LIFTED_HEIGHT = 3 * CUBE_HALF_SIZE  # a cube whose centre rose this high was picked up
DROP_HEIGHT = 0.05  # a spoiled episode lets go here: just after the lift, far from the bin
PERTURBATIONS = ("nudged_cube", "dropped_cube")
# LeRobot's streaming encoder drops a frame when its queue stays full for 0.1 s (a starved CPU)
# and only logs a warning; this logger is where the warning appears.
ENCODER_LOGGER = "lerobot.datasets.video_utils"


def draw_distractor(config: RecordConfig, target: str, rng: np.random.Generator) -> tuple[str, ...] | None:
    """The cubes of one attempt: the target and one distractor, or None for the default table.

    Nothing is drawn without distractors, so such datasets see the same random numbers as before.
    """
    if config.distractor_colors is None:
        return None
    others = [c for c in config.distractor_colors if c != target]
    return target, str(rng.choice(others))


class EpisodeSpoiler:
    """Spoils an episode the way a human demonstration goes wrong: a missed grasp or a drop."""

    def __init__(self, kind: str | None, rng: np.random.Generator):
        self.kind = kind
        self.rng = rng
        self.gripper_forced_open = False

    def after_planning(self, robot: SO100SimRobot, color: str) -> None:
        if self.kind == "nudged_cube":  # the expert now reaches for where the cube *was*
            direction = self.rng.uniform(0, 2 * np.pi)
            robot.sim.nudge_cube(color, 0.035 * np.array([np.cos(direction), np.sin(direction)]))

    def adjust(self, action: np.ndarray, cube_height: float) -> np.ndarray:
        if self.kind == "dropped_cube" and cube_height > DROP_HEIGHT:
            self.gripper_forced_open = True
        if self.gripper_forced_open:
            action = action.copy()
            action[GRIPPER_INDEX] = 100.0
        return action


def record_episode(robot: SO100SimRobot, dataset: LeRobotDataset, color: str, seed: int,
                   spoiler: EpisodeSpoiler, config: RecordConfig, cubes: tuple[str, ...] | None = None) -> str | None:
    """Record one attempt into the dataset's episode buffer; return why it failed, or None.

    ``cubes``: the cubes on the table (None: the simulator's default ones). The episode's look comes from
    its scene seed alone, so the same seed gives the same scene under the same look.
    """
    sim = robot.sim
    sim.reset(seed=seed, cube_color=color, cubes=cubes, look=look_for_episode(seed, config.randomize))
    expert = ScriptedExpert(sim, color)
    spoiler.after_planning(robot, color)
    task = task_for(color)
    highest = 0.0
    for _ in range(expert.n_planned_steps + round(config.settle_s * config.fps)):
        observation = robot.get_observation()
        if config.privileged_state:
            observation |= cube_pose_values(robot, color)
        height = float(sim.cube_pose(color)[2])
        highest = max(highest, height)
        action = dict(zip(robot.action_features, spoiler.adjust(expert.act(), height).tolist()))
        robot.send_action(action)
        add_frame(dataset, observation, action, task)
    if sim.is_success(color):
        return None
    return "missed_grasp" if highest < LIFTED_HEIGHT else "dropped_cube"


class DroppedFrameCounter(logging.Handler):
    """Counts the streaming encoder's "dropped frame" warnings: its only public sign of a lost frame.

    :func:`wait_for_encoder` keeps the encoder from dropping frames; should one be lost all the
    same, the video no longer lines up with the episode's timestamps, so the recorder discards
    the episode instead of saving it.
    """

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.count += "dropped" in record.getMessage()


def cube_pose_values(robot: SO100SimRobot, target_color: str) -> dict[str, float]:
    """The task cube's pose, named as in the simulated env's ``environment_state``."""
    return dict(zip(ENVIRONMENT_STATE_NAMES, robot.sim.cube_pose(target_color).tolist()))


def record_demonstrations(config: RecordConfig, progress: bool = True) -> RecordReport:
    """Record ``config.num_episodes`` successful expert episodes, alternating cube colours.

    Failed attempts are discarded and retried with a new scene. Colours alternate so each task
    gets half of the episodes, which the stratified train/validation split relies on.
    """
    robot = make_robot(config)
    dataset = open_dataset(config, dataset_features(robot, config.privileged_state))
    # Seeded by how much is already recorded: a resumed session draws new scenes, not repeats.
    rng = np.random.default_rng([config.seed, dataset.num_episodes])
    report = RecordReport(fps=config.fps)
    dropped = DroppedFrameCounter()
    logging.getLogger(ENCODER_LOGGER).addHandler(dropped)
    robot.connect()
    bar = tqdm(total=config.num_episodes, desc="recording", unit="episode", disable=not progress)
    start = time.perf_counter()
    try:
        while report.kept < config.num_episodes:
            color = config.colors[dataset.num_episodes % len(config.colors)]
            kind = rng.choice(PERTURBATIONS) if rng.random() < config.perturbation_rate else None
            report.perturbed += kind is not None
            scene_seed = int(rng.integers(2**31))
            cubes = draw_distractor(config, color, rng)
            dropped.count = 0
            failure = record_episode(robot, dataset, color, scene_seed, EpisodeSpoiler(kind, rng), config, cubes)
            if failure is None and dropped.count:
                failure = "dropped_frames"
            if failure is not None:
                dataset.clear_episode_buffer()
                report.discarded[failure] = report.discarded.get(failure, 0) + 1
                continue
            report.frames += dataset.writer.episode_buffer["size"]
            save_start = time.perf_counter()
            dataset = save_episode_safely(dataset, config)
            report.save_s += time.perf_counter() - save_start
            report.kept += 1
            bar.update()
    finally:
        bar.close()
        logging.getLogger(ENCODER_LOGGER).removeHandler(dropped)
        robot.disconnect()
        dataset.finalize()
        repair_interrupted_save(config.root)
    report.wall_s = time.perf_counter() - start
    report.total_episodes = dataset.num_episodes
    return report


def ensure_demonstrations(course: CourseConfig, colors: tuple[str, ...] = DEFAULT_CUBES,
                          progress: bool = True, randomize: Randomization | None = None
                          ) -> tuple[Path, RecordReport | None]:
    """Record a course dataset, or only the episodes it still lacks; return its root.

    Every notebook after 02 calls this, so each can run on its own: the first one to need the
    data records it, the others reuse it from the workspace. ``randomize`` gives the randomized
    dataset beside the plain one (see :func:`~course_lib.record.config.course_record_config`).
    """
    return ensure_recorded(course_record_config(course, colors, randomize), progress)


def ensure_recorded(config: RecordConfig, progress: bool = True) -> tuple[Path, RecordReport | None]:
    """Record ``config.num_episodes`` episodes into ``config.root``, or only those it still lacks.

    A session killed half-way resumes here: an interrupted save is rolled back first, then the
    missing episodes are recorded (with new scenes: the recorder's seed depends on the count).
    """
    existing = 0
    if (config.root / "meta" / "info.json").is_file():
        repair_interrupted_save(config.root)
        check_randomization(config)  # a complete dataset of another kind must not pass for this one
        existing = LeRobotDataset(config.repo_id, root=config.root).num_episodes
    if existing >= config.num_episodes:
        return config.root, None
    config.num_episodes -= existing
    config.resume = existing > 0
    return config.root, record_demonstrations(config, progress=progress)
