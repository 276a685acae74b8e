"""The two reference policies every suite can be run with, and a suite's policy by name.

The suites themselves (what each one's seeded scenes are) live in :mod:`course_lib.scenes`, below both
this package and the VLA study that shares them; they are re-exported here, where the course has always
imported them from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from course_lib.scenes import EDGE_POSITIONS, SUITES, VISUAL_FAR_VARIANTS, VISUAL_VARIANTS, read_positions, suite_scenes

__all__ = ["EDGE_POSITIONS", "SUITES", "VISUAL_FAR_VARIANTS", "VISUAL_VARIANTS", "ExpertPolicy", "RandomPolicy",
           "read_positions", "suite_policy", "suite_scenes"]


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
                 temporal_ensemble: float | None = None, base_dir: Path | None = None, device: str = "cpu"):
    """``expert``, ``random`` or a checkpoint folder (LeRobot or course VLA) as a BatchPolicy for ``scenes``.

    ``n_action_steps`` and ``temporal_ensemble`` are inference settings of a LeRobot checkpoint
    (see :func:`~course_lib.evaluate.checkpoints.load_policy`); ``base_dir`` the base of a LoRA checkpoint;
    ``device`` where a LeRobot checkpoint runs (the course's VLA runs on the CPU).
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

    return LeRobotBatchPolicy(Path(name), device=device, n_action_steps=n_action_steps,
                              temporal_ensemble=temporal_ensemble, base_dir=base_dir)
