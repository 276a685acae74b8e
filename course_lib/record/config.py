"""What to record and where (:class:`RecordConfig`), what a session did (:class:`RecordReport`).

A config is checked when it is made (unknown colours, a distractor list that leaves a target
alone), before any frame is recorded; :func:`course_record_config` gives the course's dataset
that a notebook uses at the current scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs.video import RGBEncoderConfig
from lerobot.utils.constants import OBS_STR

from course_lib.config import CourseConfig
from course_lib.sim import CUBE_COLORS
from course_lib.sim.randomize import Randomization
from course_lib.sim.scene import DEFAULT_CUBES


ENVIRONMENT_STATE = f"{OBS_STR}.environment_state"
CUBE_POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")
# Only the cube the task names, as in the env's environment_state. The other cube is left out: it
# never moves in a demonstration, and a constant input, once normalised, turns the smallest change
# at test time into a huge value.
ENVIRONMENT_STATE_NAMES = [f"target_cube.{axis}" for axis in CUBE_POSE_NAMES]


@dataclass
class RecordConfig:
    """What to record and where. ``resume=True`` appends to an existing dataset."""

    root: Path
    num_episodes: int
    repo_id: str = "local/so100_sim_pick_place"
    colors: tuple[str, ...] = DEFAULT_CUBES
    """The target cubes, taken in turn: each colour is one task."""
    distractor_colors: tuple[str, ...] | None = None
    """``None``: the simulator's default table (``DEFAULT_CUBES``). Otherwise each attempt puts the target and
    ONE other cube on the table, drawn from these colours (the target left out), so the policy must read
    the instruction to know which cube to pick."""
    cameras: tuple[str, ...] = ("front", "wrist")
    image_height: int = 480
    image_width: int = 640
    fps: int = 30
    seed: int = 0
    perturbation_rate: float = 0.1
    """Fraction of attempts the recorder spoils on purpose, so the failure filter is exercised."""
    settle_s: float = 0.5
    """Frames recorded after the expert's plan ends, so the episode shows the arm at rest."""
    privileged_state: bool = False
    """Also store the task cube's pose as ``observation.environment_state`` (for teaching baselines)."""
    randomize: Randomization | None = None
    """Domain randomization: each episode under its own light, camera pose and paint, drawn within these ranges
    from its scene seed (:func:`course_lib.sim.randomize.look_for_episode`). ``None``: every episode looks as
    the scene file does, as in every dataset recorded before. A randomized dataset keeps its ranges in
    ``course_randomization.json`` (:mod:`course_lib.record.randomized`)."""
    video_codec: str = "h264"
    """H.264 encodes about twice as fast as LeRobot's default AV1 (``"libsvtav1"``) on a 2-core CPU
    at 480×640, at the cost of larger files; both decode fast for training."""
    resume: bool = False

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        check_colors(self.colors, "colors")
        if self.distractor_colors is not None:
            check_colors(self.distractor_colors, "distractor_colors")
            alone = [c for c in self.colors if not set(self.distractor_colors) - {c}]
            if alone:
                raise ValueError(f"distractor_colors {self.distractor_colors} leave no distractor for the target "
                                 f"{alone[0]!r}: name at least one colour other than each target, or pass None")
        if not 0.0 <= self.perturbation_rate < 1.0:
            raise ValueError(f"perturbation_rate must be in [0, 1), got {self.perturbation_rate}")
        check_randomize(self.randomize, self.cameras)


def check_randomize(randomize: object, cameras: tuple[str, ...]) -> None:
    """Refuse ranges of the wrong type, and randomization where no camera would see it."""
    if randomize is not None and not isinstance(randomize, Randomization):
        raise ValueError(f"randomize must be a course_lib.sim.randomize.Randomization or None, got "
                         f"{type(randomize).__name__}: write randomize=Randomization() or "
                         "randomize=Randomization(light=(0.5, 1.7))")
    if randomize is not None and not cameras:
        raise ValueError("randomize changes only what the cameras see, and this recording has no camera: "
                         "add cameras=('front',) or pass randomize=None")


def check_colors(colors: tuple[str, ...], name: str) -> None:
    """Refuse an unknown or empty list of colours before any recording starts."""
    unknown = [c for c in colors if c not in CUBE_COLORS]
    if unknown or not colors:
        problem = f"unknown cube colours {unknown}" if unknown else "no colour given"
        raise ValueError(f"{name}: {problem}; valid colours: {', '.join(CUBE_COLORS)}")


@dataclass
class RecordReport:
    """What a recording session did: kept and discarded episodes, and how fast it ran."""

    kept: int = 0
    discarded: dict[str, int] = field(default_factory=dict)
    perturbed: int = 0
    frames: int = 0
    wall_s: float = 0.0
    save_s: float = 0.0
    """Part of ``wall_s`` spent saving kept episodes (LeRobot's save, finalize and reopen)."""
    total_episodes: int = 0
    fps: int = 30

    @property
    def attempts(self) -> int:
        return self.kept + sum(self.discarded.values())

    @property
    def realtime_factor(self) -> float:
        """Seconds of robot time recorded per second of wall time (kept episodes only)."""
        return self.frames / self.fps / self.wall_s if self.wall_s else 0.0

    def __str__(self) -> str:
        reasons = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in self.discarded.items()) or "none"
        return (f"kept {self.kept} of {self.attempts} attempts (discarded: {reasons}; {self.perturbed} spoiled on "
                f"purpose); dataset now has {self.total_episodes} episodes; {self.frames} frames in "
                f"{self.wall_s:.1f} s wall = {self.realtime_factor:.1f}x real time")


def encoding_options(config: RecordConfig) -> dict:
    """Encode video while recording (no temporary PNGs), one encoder thread per camera.

    More encoder threads only fight the renderer and the control loop for the same two cores.
    """
    preset = "ultrafast" if config.video_codec == "h264" else None  # None: LeRobot's preset for the codec
    return {"streaming_encoding": True, "encoder_threads": 1,
            "rgb_encoder": RGBEncoderConfig(vcodec=config.video_codec, preset=preset)}


def course_record_config(course: CourseConfig, colors: tuple[str, ...] = DEFAULT_CUBES,
                         randomize: Randomization | None = None) -> RecordConfig:
    """A course dataset at this scale: both cameras, the cube poses stored too.

    With the two default colours (``DEFAULT_CUBES``) it holds two tasks (the language-conditioned
    policies of later notebooks need that); with one colour it is the single-task dataset the
    baselines of notebook 04 train on, with ``single_task_episodes`` of them. The poses are
    something no real robot records; only the teaching baseline uses them. With ``randomize`` it is
    the same dataset (the same scenes and motions) under a new look per episode, in a folder of its own.
    """
    sizes = course.sizes
    both_tasks = set(colors) == set(DEFAULT_CUBES)
    task = "pick_place" if both_tasks else "pick_" + "_".join(colors)
    # One dataset per scale (their image sizes differ), and a randomized one beside the plain one.
    name = f"so100_sim_{task}_{course.scale}" + ("" if randomize is None else "_randomized")
    return RecordConfig(root=course.datasets_dir / name, repo_id=f"local/{name}", colors=tuple(colors),
                        num_episodes=sizes.record_episodes if both_tasks else sizes.single_task_episodes,
                        image_height=sizes.record_height, image_width=sizes.record_width, seed=course.seed,
                        privileged_state=True, randomize=randomize)
