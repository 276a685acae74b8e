"""``CourseVLAPolicy``: the course's :class:`~course_lib.vla.policy.VLAPolicy` behind LeRobot's policy interface.

LeRobot hands a policy float images ``(B, 3, H, W)`` in [0, 1]; the VLA was trained on uint8 frames
``(H, W, 3)``, resized by its own function. Converting back is exact for a camera's uint8 pixels, so
``select_action`` gives the very actions ``VLAPolicy.act`` gives on the same observation, and the action
queue (one generation per ``n_action_steps`` steps, batched over environments) stays VLAPolicy's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE

from course_lib.vla.lerobot_policy.configuration_course_vla import (
    EXPORT_COMMAND, LEROBOT_CONFIG, RUN_FILE, TRAIN_ELSEWHERE, TYPE, CourseVLAConfig)
from course_lib.vla.policy import VLAPolicy


class CourseVLAPolicy(PreTrainedPolicy):
    config_class = CourseVLAConfig
    name = TYPE
    resizes_camera_frames = True
    """The VLA resizes any camera frame to its own image size: a server need not insist on one."""

    def __init__(self, config: CourseVLAConfig, vla: VLAPolicy | None = None, **kwargs):
        """``vla`` is the loaded model; ``kwargs`` (dataset statistics from lerobot-train) have no use here."""
        super().__init__(config)
        if vla is None:
            raise ValueError(TRAIN_ELSEWHERE)
        config.validate_features()
        self.vla = vla
        self.model, self.head = vla.model, vla.head  # registered, so .to(device) and .eval() reach the weights

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: CourseVLAConfig | None = None,
                        **kwargs) -> CourseVLAPolicy:
        """Load the VLA model the exported folder points at (the hub options LeRobot passes do not apply)."""
        folder = Path(pretrained_name_or_path)
        if not (folder / LEROBOT_CONFIG).is_file():
            raise FileNotFoundError(f"no {LEROBOT_CONFIG} in {folder}: a {TYPE} policy loads from a local folder; "
                                    f"run `{EXPORT_COMMAND} <run>` first")
        config = config or PreTrainedConfig.from_pretrained(folder)
        model = folder / config.vla_model
        if not (model / RUN_FILE).is_file():
            raise FileNotFoundError(f"{folder / LEROBOT_CONFIG} points at the VLA model {model}, which is not there "
                                    f"(no {RUN_FILE}): run `{EXPORT_COMMAND} <run>` again for where the run is now")
        vla = VLAPolicy.from_folder(model, n_action_steps=config.n_action_steps)
        return cls(config, vla).to(config.device).eval()

    @property
    def chunk_size(self) -> int:
        """Actions per predicted chunk: the model's own (the LeRobot config holds no sizes)."""
        return self.vla.chunk_size

    def get_optim_params(self) -> dict:
        raise NotImplementedError(TRAIN_ELSEWHERE)

    def forward(self, batch: dict[str, torch.Tensor]):
        raise NotImplementedError(TRAIN_ELSEWHERE)

    def reset(self) -> None:
        """Empty the action queues; the next batch sets how many environments there are."""
        self.vla.reset(0)

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        """``(B, 6)`` actions: the next of each environment's queued chunk, generating chunks where a queue ran dry."""
        observations, tasks = self._observations(batch)
        if len(self.vla.queues) != len(tasks):
            self.vla.reset(len(tasks))
        return self._tensor(self.vla.act(observations, tasks))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        """``(B, chunk_size, 6)``: one new chunk per observation, queues untouched."""
        observations, tasks = self._observations(batch)
        return self._tensor(self.vla.generate(observations[self.vla.camera], tasks, observations["state"]))

    def _observations(self, batch: dict) -> tuple[dict[str, np.ndarray], list[str]]:
        """LeRobot's batch as VLAPolicy's observations (uint8 ``(B, H, W, 3)`` frames, states) and instructions."""
        states = batch[OBS_STATE].float().cpu().numpy()
        images = batch[self.config.camera_key]
        frames = (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        task = batch.get("task")
        if task is None:
            raise ValueError(f"the {TYPE} policy follows an instruction, and this batch has no 'task': pass --task "
                             "(lerobot-rollout) or use an env that sets one")
        tasks = [task] * len(states) if isinstance(task, str) else list(task)
        return {self.vla.camera: frames, "state": states}, tasks

    def _tensor(self, actions: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(actions, dtype=np.float32)).to(self.config.device)
