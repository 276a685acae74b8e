"""What a seeded evaluation episode is: a :class:`Scene`, the study's scenes, and the named suites.

Every policy is compared on the *same* scenes, so the scenes are defined here, below everything that
runs them: the rollout loop (:mod:`course_lib.rollout`), LeRobot's evaluation (:mod:`course_lib.evaluate`)
and the VLA studies (:mod:`course_lib.vla.study`) all import them, and this module imports none of those.
A scene is a seed plus what lies on the table; ``SO100PickPlaceEnv.reset(seed=…)`` lays out the same scene
as ``lerobot-eval`` does for that seed.

The suites, each one question on scenes fixed by their seeds:

- ``standard``: the training distribution (the seed places the cubes as ``lerobot-record`` does);
- ``spatial``: the named cube pinned at given positions (``--positions FILE``, default: the edges of
  the region the cubes are sampled from, where training saw the fewest examples);
- ``grounding``: two cubes on the table, the instruction naming each in turn (the VLA study's scenes);
- ``language``: the standard scenes, the instruction replaced by a paraphrase in turn (``--instructions
  FILE`` for your own; :mod:`~course_lib.evaluate.language`);
- ``visual``: the standard scenes under one change of appearance each, in turn (:data:`VISUAL_VARIANTS`:
  dimmer and brighter light, the camera moved or tilted, the cube repainted, a third cube on the table);
- ``visual_far``: the same kinds of change about twice as far (:data:`VISUAL_FAR_VARIANTS`), beyond the
  ranges a randomized recording covers by default (:class:`course_lib.sim.randomize.Randomization`): on
  ``visual`` such a policy interpolates between looks it was trained on, on ``visual_far`` it extrapolates.

The simulator accepts only positions a top-down grasp reaches (``course_lib.sim.scene.check_cube_xy``),
so ``spatial`` cannot go beyond the sampled region yet; widening it is a change to that check.
Nothing here imports torch, LeRobot or MuJoCo at import time: ``python -m course_lib.evaluate --help``
reads :data:`SUITES`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from course_lib.sim.look import Look

DEFAULT_START_SEED = 10_000
"""The first evaluation seed, far from the seeds a recorder uses for training episodes."""


@dataclass(frozen=True)
class Scene:
    """One evaluation episode: the seed that lays out the table, the cube to pick, what else lies there."""

    seed: int
    cube_color: str
    cubes: tuple[str, ...] | None = None
    """Colours on the table; ``None`` is the scene's default for ``cube_color`` (``default_cubes``)."""
    instruction: str | None = None
    """What the policy is told; ``None`` is the standard ``task_for(cube_color)``."""
    cube_xy: tuple[float, float] | None = None
    """Where the named cube lies (metres, table frame); ``None`` is where the seed puts it."""
    look: Look | None = None
    """The light, camera pose and cube paint (``course_lib.sim.look``); ``None`` is as recorded."""
    variant: str | None = None
    """A name for what this scene changes, so a suite can report each change on its own."""

    @property
    def task(self) -> str:
        from course_lib.sim import task_for

        return self.instruction or task_for(self.cube_color)


def seeded_scenes(cube_color: str, n_episodes: int, start_seed: int = DEFAULT_START_SEED,
                  cubes: tuple[str, ...] | None = None) -> list[Scene]:
    """``n_episodes`` scenes with consecutive seeds, as ``lerobot-eval`` numbers its episodes."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    return [Scene(start_seed + i, cube_color, cubes) for i in range(n_episodes)]


# ----- the VLA study's scenes (held-out colour and pretraining colours: course_lib.vla.datasets) -----
# vla.datasets is imported inside each function: it loads the recorder, hence LeRobot and torch (10 s).

def held_out_scenes(n: int) -> list[Scene]:
    """The held-out task (the colour no pretraining episode targets) on ``n`` seeded scenes."""
    from course_lib.vla.datasets import HELD_OUT_COLOR

    return [Scene(DEFAULT_START_SEED + i, HELD_OUT_COLOR) for i in range(n)]


def pretraining_scenes(n: int) -> list[Scene]:
    """The pretraining colours in turn on the same seeds as :func:`held_out_scenes`: what a base forgets."""
    from course_lib.vla.datasets import PRETRAIN_COLORS

    return [Scene(DEFAULT_START_SEED + i, PRETRAIN_COLORS[i % len(PRETRAIN_COLORS)]) for i in range(n)]


def grounding_scenes(n: int, named: str) -> list[Scene]:
    """Green and a pretraining colour on the table (the same pair for both instructions), ``named`` the target.

    ``named="held_out"`` names the held-out cube; anything else names the other one.
    """
    from course_lib.vla.datasets import HELD_OUT_COLOR, PRETRAIN_COLORS

    scenes = []
    for i in range(n):
        other = PRETRAIN_COLORS[i % len(PRETRAIN_COLORS)]
        cubes = (HELD_OUT_COLOR, other)
        scenes.append(Scene(DEFAULT_START_SEED + i, HELD_OUT_COLOR if named == "held_out" else other, cubes))
    return scenes


# ----- the named suites -----

SUITES: tuple[str, ...] = ("standard", "spatial", "grounding", "language", "visual", "visual_far")
EDGE_POSITIONS: tuple[tuple[float, float], ...] = (
    (0.095, 0.0), (0.225, 0.0), (0.195, -0.1125), (0.06, 0.2), (0.215, 0.07), (0.12, 0.12),
)
"""The default ``spatial`` positions (metres): near the inner and outer radius (0.09, 0.23 m) and the
directions (-30 and 73 degrees, the bin blocks -45) of the region cubes are sampled from, clear of the bin."""


VISUAL_VARIANTS: dict[str, dict] = {
    "dim_light": {"look": {"light": 0.6}},
    "bright_light": {"look": {"light": 1.5}},
    "camera_moved_2cm": {"look": {"camera_shift": (0.0, 0.02, 0.0)}},
    "camera_tilted_3deg": {"look": {"camera_pitch_deg": 3.0}},
    "cube_dark_red": {"look": {"cube_rgb": (0.55, 0.05, 0.05)}},
    "distractor": {"extra_cube": "yellow"},
}
"""One change each; ``look`` holds the fields of :class:`course_lib.sim.look.Look`, ``extra_cube`` adds a cube."""

VISUAL_FAR_VARIANTS: dict[str, dict] = {
    "very_dim_light": {"look": {"light": 0.3}},
    "very_bright_light": {"look": {"light": 2.5}},
    "camera_moved_6cm": {"look": {"camera_shift": (0.0, 0.06, 0.0)}},
    "camera_tilted_10deg": {"look": {"camera_pitch_deg": 10.0}},
    "cube_very_dark": {"look": {"cube_shade": 0.35}},
}
"""The ``visual`` suite's changes of appearance about twice as far: outside the default randomization's ranges."""


def suite_scenes(suite: str, n_episodes: int, start_seed: int = DEFAULT_START_SEED, cube_color: str = "red",
                 positions: list[tuple[float, float]] | None = None,
                 instructions: list[str] | None = None) -> list[Scene]:
    """The ``n_episodes`` scenes of ``suite`` (seeds from ``start_seed``).

    ``positions`` only for ``spatial``, ``instructions`` only for ``language`` (each taken in turn).
    """
    _check_suite_arguments(suite, positions, instructions)
    scenes = seeded_scenes(cube_color, n_episodes, start_seed)
    if suite == "spatial":
        positions = positions or list(EDGE_POSITIONS)
        return [Scene(s.seed, cube_color, cube_xy=positions[i % len(positions)]) for i, s in enumerate(scenes)]
    if suite in ("visual", "visual_far"):
        variants = VISUAL_VARIANTS if suite == "visual" else VISUAL_FAR_VARIANTS
        names = list(variants)
        return [_visual_scene(s, names[i % len(names)], variants) for i, s in enumerate(scenes)]
    if suite == "language":
        from course_lib.evaluate.language import paraphrases

        instructions = instructions or paraphrases(cube_color)
        return [replace(s, instruction=instructions[i % len(instructions)]) for i, s in enumerate(scenes)]
    if suite == "grounding":
        return _grounding_suite(n_episodes, start_seed)
    return scenes


def _check_suite_arguments(suite: str, positions, instructions) -> None:
    """Refuse an unknown suite, or an option of another suite, before any scene is laid out."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if positions is not None and suite != "spatial":
        raise ValueError(f"positions are for the spatial suite only, not {suite!r}: add --suite spatial")
    if instructions is not None and suite != "language":
        raise ValueError(f"instructions are for the language suite only, not {suite!r}: add --suite language")


def _visual_scene(scene: Scene, variant: str, variants: dict[str, dict]) -> Scene:
    from course_lib.sim.look import Look
    from course_lib.sim.scene import default_cubes

    change = variants[variant]
    cubes = scene.cubes
    if "extra_cube" in change:
        cubes = (*(cubes or default_cubes(scene.cube_color, scene.seed)), change["extra_cube"])
    return replace(scene, cubes=cubes, look=Look(**change.get("look", {})), variant=variant)


def _grounding_suite(n_episodes: int, start_seed: int) -> list[Scene]:
    """:func:`grounding_scenes`' tables, naming green on even and the other cube on odd episodes."""
    named_green, named_other = grounding_scenes(n_episodes, "held_out"), grounding_scenes(n_episodes, "pretrain")
    chosen = [green if i % 2 == 0 else other for i, (green, other) in enumerate(zip(named_green, named_other))]
    return [replace(scene, seed=scene.seed - DEFAULT_START_SEED + start_seed) for scene in chosen]


def read_positions(path: Path) -> list[tuple[float, float]]:
    """Cube positions from a text file: one ``x y`` per line in metres (table frame); ``#`` starts a comment.

    Every line is checked before any episode runs: a typo found after an hour of evaluation costs the hour.
    """
    from course_lib.sim import SO100Sim
    from course_lib.sim.scene import check_cube_xy

    bin_xy = SO100Sim().bin_center()[:2]
    positions = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        text = line.split("#")[0].strip()
        if not text:
            continue
        try:
            x, y = (float(value) for value in text.split())
            positions.append(tuple(check_cube_xy((x, y), bin_xy).tolist()))
        except ValueError as error:
            reason = error if "reachable" in str(error) else "expected two numbers 'x y' in metres"
            raise ValueError(f"{path}, line {number} ({text!r}): {reason}") from None
    if not positions:
        raise ValueError(f"{path} holds no positions: write one 'x y' (metres) per line")
    return positions
