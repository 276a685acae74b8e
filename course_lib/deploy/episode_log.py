"""Deployment logging: every observation and command of a deployed policy, kept for the next fine-tune.

What a policy met in deployment is the data it most lacks: the situations it got itself into, the
moments the safety filter had to step in, the episodes it failed. :class:`DeploymentLogger` writes
them as a LeRobotDataset with the layout ``lerobot-record`` gives the SO-100 (``observation.state``,
``observation.images.front``, ``action``; built with ``hw_to_dataset_features``, as
:mod:`course_lib.record` does), so the course's training code reads it like any recording. The
``action`` is what the arm was *commanded* (after the safety filter), the thing the arm actually did.

Per frame, three extra features say how much of it was the policy's own doing:

* ``deploy.intervened`` (bool): the safety filter changed or refused this tick's command;
* ``deploy.hold`` (bool): no fresh action this tick, the last command was sent again;
* ``deploy.interventions`` (int64, one count per kind in ``INTERVENTION_KINDS``): which checks fired.

Each episode's outcome is known only after its last frame, so it is not a frame feature: it goes to
a sidecar file next to the dataset, ``ROOT/deploy_outcomes.json``::

    [{"episode_index": 0, "success": true, "frames": 212, "intervened_frames": 3, "held_frames": 9}, ...]

Read it with :func:`episode_outcomes`, e.g. to fine-tune on the successful episodes only, or to
weigh the failures. Every episode is saved and finalized as it ends (the recorder's kill-safe save),
so a killed process loses at most the episode in progress; an outcome written for an episode whose
save was cut short is dropped when the dataset is next opened.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE, OBS_STR
from lerobot.utils.feature_utils import hw_to_dataset_features

from course_lib.deploy.safety import INTERVENTION_KINDS
from course_lib.record import RecordConfig, open_dataset, save_episode_safely, wait_for_encoder
from course_lib.sim.units import FEATURE_NAMES

OUTCOMES_FILE = "deploy_outcomes.json"
INTERVENED, HOLD, INTERVENTIONS = "deploy.intervened", "deploy.hold", "deploy.interventions"


def deployment_features(cameras: dict[str, tuple[int, int, int]]) -> dict[str, dict]:
    """The dataset's features: the SO-100's as ``lerobot-record`` lays them out, plus the deployment flags."""
    joints = {name: float for name in FEATURE_NAMES}
    return {
        **hw_to_dataset_features(joints, ACTION),
        **hw_to_dataset_features({**joints, **cameras}, OBS_STR),
        INTERVENED: {"dtype": "bool", "shape": (1,), "names": None},
        HOLD: {"dtype": "bool", "shape": (1,), "names": None},
        INTERVENTIONS: {"dtype": "int64", "shape": (len(INTERVENTION_KINDS),), "names": list(INTERVENTION_KINDS)},
    }


def episode_outcomes(root: str | Path) -> list[dict[str, Any]]:
    """The outcome of every saved episode of the deployment dataset at ``root``, by episode index."""
    path = Path(root) / OUTCOMES_FILE
    return json.loads(path.read_text()) if path.is_file() else []


class DeploymentLogger:
    """Writes each control tick as one dataset frame; one dataset episode per deployed episode.

    ``cameras`` names each camera of the observation with its ``(height, width, 3)`` shape. ``task``
    is the instruction stored with the frames; set the attribute before an episode with another
    one. An existing dataset at ``root`` is appended to, if its features are the same.

        log = DeploymentLogger("workspace/deployments/act_red", task=instruction)
        run_episode(client, robot, instruction, on_tick=log.on_tick)
        log.end_episode(success=robot.success())
        log.close()
    """

    def __init__(self, root: str | Path, task: str, fps: int = 30,
                 cameras: dict[str, tuple[int, int, int]] | None = None,
                 repo_id: str = "local/so100_deployment"):
        self.task = task
        self.cameras = cameras if cameras is not None else {"front": (96, 128, 3)}
        root = Path(root)
        # The recorder's settings, so that opening, resuming and saving take its kill-safe path.
        self._config = RecordConfig(root=root, num_episodes=0, repo_id=repo_id, fps=fps,
                                    resume=(root / "meta" / "info.json").is_file())
        self.dataset = open_dataset(self._config, deployment_features(self.cameras))
        self._outcomes = [outcome for outcome in episode_outcomes(root)  # drop any of a save cut short
                          if outcome["episode_index"] < self.dataset.num_episodes]
        self._episode = _EpisodeTally()

    @property
    def root(self) -> Path:
        return self._config.root

    def log(self, observation: dict[str, np.ndarray], action: np.ndarray, interventions: Sequence[str],
            hold: bool = False) -> None:
        """One tick: the observation the policy saw, the command sent, the kinds of intervention.

        ``interventions`` are kinds such as ``"velocity"`` (``Tick.interventions``, or
        ``[i.kind for i in safe_action.interventions]``).
        """
        unknown = sorted(set(interventions) - set(INTERVENTION_KINDS))
        if unknown:
            raise ValueError(f"unknown intervention kinds {unknown}; kinds: {', '.join(INTERVENTION_KINDS)}")
        counts = np.array([list(interventions).count(kind) for kind in INTERVENTION_KINDS], dtype=np.int64)
        frame = {OBS_STATE: np.asarray(observation["state"], dtype=np.float32),
                 ACTION: np.asarray(action, dtype=np.float32),
                 INTERVENED: np.array([counts.any()]), HOLD: np.array([bool(hold)]), INTERVENTIONS: counts,
                 "task": self.task}
        for camera in self.cameras:
            frame[f"{OBS_IMAGES}.{camera}"] = observation[camera]
        wait_for_encoder(self.dataset)
        self.dataset.add_frame(frame)
        self._episode.count(bool(counts.any()), hold)

    def on_tick(self, observation: dict[str, np.ndarray], tick: Any) -> None:
        """:meth:`log` for a :class:`~course_lib.deploy.trace.Tick`: pass it as ``ControlLoop(on_tick=...)``."""
        self.log(observation, tick.action, tick.interventions, hold=tick.hold)

    def end_episode(self, success: bool) -> None:
        """Save the episode and its outcome; after this, a kill can no longer lose it."""
        if self._episode.frames == 0:
            raise ValueError("end_episode() with no frames logged: call log() every tick of the episode first")
        self._outcomes.append({"episode_index": self.dataset.num_episodes, "success": bool(success),
                               **self._episode.as_dict()})
        self._write_outcomes()  # first: an outcome without its episode is dropped on the next open
        self.dataset = save_episode_safely(self.dataset, self._config)
        self._episode = _EpisodeTally()

    def close(self) -> None:
        """Finalize the dataset; frames of an episode not ended are discarded (its outcome is unknown)."""
        if self._episode.frames:
            self.dataset.clear_episode_buffer()
        self.dataset.finalize()

    def _write_outcomes(self) -> None:
        """Replace the sidecar in one step, so a kill never leaves half a JSON file."""
        path = self.root / OUTCOMES_FILE
        partial = path.with_suffix(".json.partial")
        partial.write_text(json.dumps(self._outcomes, indent=1))
        os.replace(partial, path)


class _EpisodeTally:
    """Frame counts of the episode in progress, for its outcome entry."""

    def __init__(self) -> None:
        self.frames = self.intervened_frames = self.held_frames = 0

    def count(self, intervened: bool, hold: bool) -> None:
        self.frames += 1
        self.intervened_frames += intervened
        self.held_frames += hold

    def as_dict(self) -> dict[str, int]:
        return {"frames": self.frames, "intervened_frames": self.intervened_frames, "held_frames": self.held_frames}
