"""``CourseVLAConfig``: what LeRobot's ``config.json`` says about an exported course VLA.

The config holds no weights and no sizes: the model folder it points at (``vla_model``) keeps its own
``vla_run.json``, so a run trained further after the export is loaded as it is now, not as it was.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

TYPE = "course_vla"
LEROBOT_CONFIG = "config.json"
RUN_FILE = "vla_run.json"  # course_lib.vla.checkpoints.RUN_FILE, named here: LeRobot's CLIs import this module
# at start-up (the plugin), and that one imports transformers
EXPORT_COMMAND = "python -m course_lib.vla.lerobot_policy.export"
TRAIN_ELSEWHERE = (f"the {TYPE} policy is trained with `python -m course_lib.vla.train`, not lerobot-train; "
                   f"export a trained run with `{EXPORT_COMMAND} <run>` and load it with --policy.path=<run>")


@PreTrainedConfig.register_subclass(TYPE)
@dataclass
class CourseVLAConfig(PreTrainedConfig):
    vla_model: str = "best"
    """The VLA model folder (a run's ``best/``, ``last/`` or a saved base), relative to this config's folder."""
    n_action_steps: int | None = None
    """Actions of each predicted chunk run before the model looks again; ``None``: the whole chunk."""
    push_to_hub: bool = False  # LeRobot's default (True) would try to upload; the course is offline

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"--policy.n_action_steps must be at least 1 (or left out for the whole chunk), "
                             f"got {self.n_action_steps}")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError(TRAIN_ELSEWHERE)

    def get_scheduler_preset(self):
        raise NotImplementedError(TRAIN_ELSEWHERE)

    def validate_features(self) -> None:
        """The VLA sees the joint state and one camera; any other input would be ignored, so refuse it early."""
        images = sorted(self.image_features)
        if self.robot_state_feature is None or len(images) != 1:
            raise ValueError(f"a {TYPE} config needs observation.state and exactly one observation.images.<camera> "
                             f"input, not {sorted(self.input_features or {})}: export the run again with "
                             f"`{EXPORT_COMMAND} <run>`")

    @property
    def camera_key(self) -> str:
        """``observation.images.<camera>``: the one camera the model was trained on."""
        return next(iter(self.image_features))


def vla_model_folder(folder: Path) -> Path:
    """The VLA model behind ``folder``: its ``vla_model`` if it is an exported ``course_vla`` folder, else itself.

    Lets the course's own tools (the deploy server's ``--kind vla``) take either folder.
    """
    folder = Path(folder)
    config = folder / LEROBOT_CONFIG
    if not config.is_file() or (folder / RUN_FILE).is_file():  # a model folder's config.json is transformers'
        return folder
    settings = json.loads(config.read_text())
    return folder / settings.get("vla_model", "best") if settings.get("type") == TYPE else folder
