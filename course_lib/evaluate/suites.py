"""Named, seeded evaluation suites, and the two reference policies every suite can be run with.

One success rate on the training distribution hides what a policy has not learnt. A suite asks
one question, on scenes fixed by their seeds so every policy meets the same ones:

- ``standard``: the training distribution (the seed places the cubes as ``lerobot-record`` does);
- ``spatial``: the named cube pinned at given positions (``--positions FILE``, default: the edges of
  the region the cubes are sampled from, where training saw the fewest examples);
- ``grounding``: two cubes on the table, the instruction naming each in turn (``vla.study``'s scenes);
- ``language``: the standard scenes, the instruction replaced by a paraphrase in turn (``--instructions
  FILE`` for your own; :mod:`~course_lib.evaluate.language`);
- ``visual``: the standard scenes under one change of appearance each, in turn (:data:`VISUAL_VARIANTS`:
  dimmer and brighter light, the camera moved or tilted, the cube repainted, a third cube on the table).

The simulator accepts only positions a top-down grasp reaches (``course_lib.sim.scene.check_cube_xy``),
so ``spatial`` cannot go beyond the sampled region yet; widening it is a change to that check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from course_lib.evaluate.success_rate import DEFAULT_START_SEED

SUITES: tuple[str, ...] = ("standard", "spatial", "grounding", "language", "visual")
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


def _visual_scene(scene, variant: str):
    from dataclasses import replace

    from course_lib.sim.look import Look
    from course_lib.sim.scene import default_cubes

    change = VISUAL_VARIANTS[variant]
    cubes = scene.cubes
    if "extra_cube" in change:
        cubes = (*(cubes or default_cubes(scene.cube_color, scene.seed)), change["extra_cube"])
    return replace(scene, cubes=cubes, look=Look(**change.get("look", {})), variant=variant)


def suite_scenes(suite: str, n_episodes: int, start_seed: int = DEFAULT_START_SEED, cube_color: str = "red",
                 positions: list[tuple[float, float]] | None = None, instructions: list[str] | None = None):
    """The ``n_episodes`` scenes of ``suite`` (seeds from ``start_seed``).

    ``positions`` only for ``spatial``, ``instructions`` only for ``language`` (each taken in turn).
    """
    from course_lib.rollout import Scene, seeded_scenes

    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if positions is not None and suite != "spatial":
        raise ValueError(f"positions are for the spatial suite only, not {suite!r}: add --suite spatial")
    if instructions is not None and suite != "language":
        raise ValueError(f"instructions are for the language suite only, not {suite!r}: add --suite language")
    scenes = seeded_scenes(cube_color, n_episodes, start_seed)
    if suite == "spatial":
        positions = positions or list(EDGE_POSITIONS)
        return [Scene(s.seed, cube_color, cube_xy=positions[i % len(positions)]) for i, s in enumerate(scenes)]
    if suite == "visual":
        variants = list(VISUAL_VARIANTS)
        return [_visual_scene(s, variants[i % len(variants)]) for i, s in enumerate(scenes)]
    if suite == "language":
        from dataclasses import replace

        from course_lib.evaluate.language import paraphrases

        instructions = instructions or paraphrases(cube_color)
        return [replace(s, instruction=instructions[i % len(instructions)]) for i, s in enumerate(scenes)]
    if suite == "grounding":
        return _grounding_scenes(n_episodes, start_seed)
    return scenes


def _grounding_scenes(n_episodes: int, start_seed: int):
    """``vla.study``'s green-plus-one-other tables, naming green on even and the other cube on odd episodes."""
    from dataclasses import replace

    from course_lib.vla.study import grounding_scenes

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


class ExpertPolicy:
    """The scripted expert as a :class:`~course_lib.rollout.BatchPolicy`: it plans each scene in a twin simulator.

    It reads the true cube pose, so it bounds what a policy can reach on a suite: a scene the expert
    fails is a scene no learner should be blamed for. It needs the scenes (in the order they will run).
    """

    def __init__(self, scenes):
        self.pending = list(scenes)

    def reset(self, n_envs: int) -> None:
        from course_lib.sim import SO100Sim, ScriptedExpert

        if len(self.pending) < n_envs:
            raise ValueError(f"the expert was given {len(self.pending)} more scene(s) but asked to play {n_envs}: "
                             "make a new ExpertPolicy(scenes) with the scenes you pass to run_episodes")
        batch, self.pending = self.pending[:n_envs], self.pending[n_envs:]
        self.experts = []
        for scene in batch:
            twin = SO100Sim()
            twin.reset(scene.seed, cube_color=scene.cube_color, cube_xy=scene.cube_xy, cubes=scene.cubes)
            self.experts.append(ScriptedExpert(twin, scene.cube_color))

    def act(self, observations, tasks, active) -> np.ndarray:
        return np.stack([expert.act() for expert in self.experts])


class RandomPolicy:
    """Uniformly random joint targets within the joint limits: the floor every learnt policy must beat."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self, n_envs: int) -> None:
        pass

    def act(self, observations, tasks, active) -> np.ndarray:
        from course_lib.sim.units import LOWER_LIMITS, UPPER_LIMITS

        return self.rng.uniform(LOWER_LIMITS, UPPER_LIMITS, size=(len(tasks), len(LOWER_LIMITS)))


def suite_policy(name: str, scenes, seed: int = 0, n_action_steps: int | None = None,
                 temporal_ensemble: float | None = None, base_dir: Path | None = None):
    """``expert``, ``random`` or a checkpoint folder (LeRobot or course VLA) as a BatchPolicy for ``scenes``.

    ``n_action_steps`` and ``temporal_ensemble`` are inference settings of a LeRobot checkpoint
    (see :func:`~course_lib.evaluate.checkpoints.load_policy`); ``base_dir`` the base of a LoRA checkpoint.
    """
    if name in ("expert", "random") and (n_action_steps, temporal_ensemble, base_dir) != (None, None, None):
        raise ValueError(f"--n-action-steps, --temporal-ensemble and --base-dir set how a trained checkpoint loads and "
                         f"runs; the {name} policy has none: drop them")
    if name == "expert":
        return ExpertPolicy(scenes)
    if name == "random":
        return RandomPolicy(seed)
    from course_lib.evaluate.checkpoints import is_vla_run, resolve_checkpoint

    if is_vla_run(Path(name)):
        from course_lib.vla.policy import VLAPolicy

        return VLAPolicy.from_folder(Path(name), base_dir=base_dir)
    resolve_checkpoint(Path(name))  # a wrong path fails before torch loads
    from course_lib.rollout import LeRobotBatchPolicy

    return LeRobotBatchPolicy(Path(name), n_action_steps=n_action_steps, temporal_ensemble=temporal_ensemble,
                              base_dir=base_dir)
