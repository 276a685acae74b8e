"""The VLA study's datasets: many tasks to pretrain on, a few demonstrations of a held-out one.

The VLA guide's claim is that a model pretrained on many tasks learns a new one from a few
demonstrations better than a model trained on those few alone. To test it honestly, one colour
(``HELD_OUT_COLOR``) is never a target in pretraining — it only appears as a distractor, as an
unfamiliar object would on a real table — and the fine-tuning sets hold only that task.

Each set can also be recorded under the recorder's domain randomization (``randomize=Randomization()``,
:mod:`course_lib.sim.randomize`), in a folder of its own; the shipped base was pretrained on plain ones.
"""

from __future__ import annotations

from course_lib.config import CourseConfig
from course_lib.record import RecordConfig
from course_lib.sim.randomize import Randomization
from course_lib.sim.scene import CUBE_COLORS

HELD_OUT_COLOR = "green"
PRETRAIN_COLORS: tuple[str, ...] = tuple(c for c in CUBE_COLORS if c != HELD_OUT_COLOR)
FINETUNE_SEED_OFFSET = 1000
"""Fine-tuning sets draw their scenes from other seeds than the pretraining set and each other."""


def _config(course: CourseConfig, name: str, colors: tuple[str, ...], episodes: int, seed: int,
            privileged_state: bool = False, randomize: Randomization | None = None) -> RecordConfig:
    sizes = course.sizes
    name = f"so100_sim_vla_{name}_{course.scale}" + ("" if randomize is None else "_randomized")
    return RecordConfig(root=course.datasets_dir / name, repo_id=f"local/{name}", num_episodes=episodes,
                        colors=colors, distractor_colors=CUBE_COLORS, cameras=("front",),
                        image_height=sizes.record_height, image_width=sizes.record_width,
                        seed=seed, perturbation_rate=0.0, privileged_state=privileged_state, randomize=randomize)


def pretraining_config(course: CourseConfig, episodes: int, randomize: Randomization | None = None) -> RecordConfig:
    """Every task but the held-out one, colours in turn, each scene with one other cube beside the target.

    The target cube's pose is stored too (``observation.environment_state``): the base also learns to
    answer "where is the <colour> cube?", as a VLM learns to see before a VLA learns to act. Only a
    simulator has these labels; the fine-tuning sets, like a real robot's, do not.
    """
    return _config(course, "pretrain", PRETRAIN_COLORS, episodes, course.seed, privileged_state=True, randomize=randomize)


def finetuning_config(course: CourseConfig, episodes: int, randomize: Randomization | None = None,
                      privileged_state: bool = False) -> RecordConfig:
    """``episodes`` demonstrations of the held-out task (a separate dataset per size, from its own seeds).

    ``privileged_state`` also stores the cube's pose, which a look-first head (:mod:`course_lib.vla.look_first`)
    trains its cue on; a real robot's demonstrations have no such labels.
    """
    name = f"{HELD_OUT_COLOR}_n{episodes}" + ("_with_poses" if privileged_state else "")
    return _config(course, name, (HELD_OUT_COLOR,), episodes, course.seed + FINETUNE_SEED_OFFSET + episodes,
                   privileged_state, randomize)
