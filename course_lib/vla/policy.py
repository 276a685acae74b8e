"""A trained VLA as a rollout policy: observations in, one action per environment out.

The model predicts a *chunk* of ``chunk_size`` actions at once (60 tokens for 10 steps); generating
them is the expensive part. The policy keeps a queue of ``n_action_steps`` actions per environment
and, whenever any queue runs dry, generates new chunks for **all** environments that need one in a
single batched call: with 10 environments in lockstep that is one generation per
``n_action_steps`` steps instead of ten.

Camera frames are resized with :func:`course_lib.vla.data.resize_frames`, the function that built
the training cache, so the model sees the same pixels in the simulator as in its dataset.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from pathlib import Path

import numpy as np

from course_lib.vla.data import ImageSize, resize_frames
from course_lib.vla.checkpoints import RUN_FILE, recorded_base, resolve_run_folder

ADAPTER_CONFIG = "adapter_config.json"
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
"""``course_lib.sim.units.MOTOR_NAMES`` without importing MuJoCo: a policy may serve a real arm."""

log = logging.getLogger(__name__)


class VLAPolicy:
    """Closed-loop control with a VLA: ``reset(n_envs)``, then ``act(observations, tasks)`` every step."""

    def __init__(self, model, processor, action_tok, state_tok, chunk_size: int, n_action_steps: int,
                 max_text_tokens: int, image_size: ImageSize, camera: str = "front", head=None, shows_state: bool = True):
        if not 1 <= n_action_steps <= chunk_size:
            raise ValueError(f"n_action_steps must be between 1 and chunk_size={chunk_size}, got {n_action_steps}.")
        self.model = model.eval()
        self.head, self.shows_state = head, shows_state
        """An OFT head (:mod:`course_lib.vla.oft`): one pass per chunk instead of token decoding; None: tokens."""
        self.processor, self.action_tok, self.state_tok = processor, action_tok, state_tok
        self.chunk_size, self.n_action_steps = chunk_size, n_action_steps
        self.max_text_tokens, self.image_size, self.camera = max_text_tokens, image_size, camera
        self.queues: list[deque[np.ndarray]] = []
        self.generation_calls = 0
        """Batched ``generate_actions`` calls so far."""
        self.chunks_generated = 0
        """Chunks generated so far (one per environment that needed one, per call)."""
        self.generation_s = 0.0
        """Seconds spent generating: ``chunks_generated * chunk_size / generation_s`` is the action rate."""

    @classmethod
    def from_folder(cls, folder: Path, merge: bool = True, n_action_steps: int | None = None,
                    base_dir: Path | None = None) -> VLAPolicy:
        """Load a run's ``best/`` (given the run folder, ``best/``, ``last/`` or a saved base).

        A LoRA run's folder holds only the adapter; it is applied to the base it was trained on
        (``base_dir`` overrides the recorded path, e.g. after moving the base) and, with
        ``merge=True``, folded into the weights: same outputs, no adapter overhead per token.
        """
        from course_lib.vla.action_tokenizer import load_tokenizers
        from course_lib.vla.base import load_base, missing_folder_error
        from course_lib.vla.oft import load_head
        from course_lib.vla.prompt import model_image_shape

        if not Path(folder).is_dir():
            raise missing_folder_error(folder)
        folder = resolve_run_folder(Path(folder))
        info = run_info(folder)
        if (folder / ADAPTER_CONFIG).is_file():
            from course_lib.vla.lora import load_adapter, merge_lora

            base = Path(base_dir) if base_dir else recorded_base(folder, info)
            if base is None or not base.is_dir():
                raise FileNotFoundError(
                    f"The LoRA adapter in {folder} belongs to the base at {base_dir or info.get('base_dir')}, which is "
                    "not there. Pass base_dir= (or --base-dir) the pretrained base it was trained on.")
            model, processor, _, _ = load_base(resolve_run_folder(base))
            model = load_adapter(model, folder)
            if merge:
                model = merge_lora(model)
            action_tok, state_tok = load_tokenizers(folder)
        else:
            model, processor, action_tok, state_tok = load_base(folder)
        chunk_size = int(info["chunk_size"])
        return cls(model, processor, action_tok, state_tok, chunk_size=chunk_size,
                   n_action_steps=n_action_steps or chunk_size, max_text_tokens=int(info["max_text_tokens"]),
                   image_size=model_image_shape(processor), camera=info.get("camera", "front"),
                   head=load_head(folder), shows_state=bool(info.get("shows_state", True)))

    def reset(self, n_envs: int) -> None:
        """Empty every queue: call at the start of each batch of episodes."""
        self.queues = [deque() for _ in range(n_envs)]
        self.state_clipped = np.zeros(n_envs, dtype=int)
        """Per environment: joint-state values outside the training statistics, clipped before tokenizing."""

    def note_clipped_states(self, envs: list[int], states: np.ndarray) -> None:
        """Count state values outside [q01, q99], and warn once per episode: the model never saw such a pose.

        The tokenizer clips them to the edge bin, so the model acts as if the arm stood at the edge: right
        for a reading a hair outside, wrong for a far one (a calibration off by 90 degrees, say).
        """
        low, high = self.state_tok.low, self.state_tok.high
        for env, state in zip(envs, states):
            outside = (state < low) | (state > high)
            if outside.any() and not self.state_clipped[env]:
                joints = ", ".join(f"{JOINT_NAMES[j]} {state[j]:.1f} (trained on {low[j]:.1f} to {high[j]:.1f})"
                                   for j in np.flatnonzero(outside))
                log.warning("environment %d: joint state outside the training statistics, clipped: %s. Check the "
                            "calibration if this is far outside.", env, joints)
            self.state_clipped[env] += int(outside.sum())

    def act(self, observations: dict[str, np.ndarray], tasks: list[str],
            active: np.ndarray | None = None) -> np.ndarray:
        """(B, 6) float32 actions in LeRobot units, one per environment.

        ``observations`` holds the camera frames (``"front"``: (B, H, W, 3) uint8 at any size) and
        ``"state"`` (B, 6); ``tasks`` the instruction of each environment. ``active`` (B,) bools marks
        the environments whose episode still runs: a finished one gets no new chunk (its action, the
        current state, is ignored by the caller), which saves generations in a lock-step batch.
        """
        images, states = observations[self.camera], np.asarray(observations["state"], dtype=np.float32)
        if len(self.queues) != len(states) or len(images) != len(states) or len(tasks) != len(states):
            raise ValueError(
                f"act got {len(images)} images, {len(states)} states and {len(tasks)} tasks for "
                f"{len(self.queues)} environments; call reset(n_envs) first and pass one of each per environment.")
        running = np.ones(len(states), dtype=bool) if active is None else np.asarray(active, dtype=bool)
        empty = [index for index, queue in enumerate(self.queues) if not queue and running[index]]
        if empty:
            if self.shows_state:
                self.note_clipped_states(empty, states[empty])
            chunks = self.generate(images[empty], [tasks[index] for index in empty], states[empty])
            for index, chunk in zip(empty, chunks):
                self.queues[index].extend(chunk[:self.n_action_steps])
        return np.stack([queue.popleft() if queue else state for queue, state in zip(self.queues, states)]
                        ).astype(np.float32)

    def generate(self, images: np.ndarray, tasks: list[str], states: np.ndarray) -> np.ndarray:
        """One batched generation: (B, chunk_size, 6) actions for these frames."""
        from course_lib.vla.inference import generate_actions, generate_oft_actions

        start = time.perf_counter()
        frames = resize_frames(np.asarray(images), self.image_size)
        if self.head is None:
            chunks = generate_actions(self.model, self.processor, self.state_tok, self.action_tok, frames, tasks,
                                      states, self.chunk_size, self.max_text_tokens, self.shows_state)
        else:
            chunks = generate_oft_actions(self.model, self.head, self.processor, self.state_tok, self.action_tok,
                                          frames, tasks, states, self.chunk_size, self.max_text_tokens, self.shows_state)
        self.generation_s += time.perf_counter() - start
        self.generation_calls += 1
        self.chunks_generated += len(tasks)
        if not np.isfinite(chunks).all():
            raise RuntimeError("The model produced non-finite actions; its tokenizer statistics are broken "
                               "(check action_tokenizer.json in the model folder).")
        return chunks


def run_info(folder: Path) -> dict:
    """What a training run recorded about its model (chunk size, prompt length, base), or a clear error."""
    path = folder / RUN_FILE
    if path.is_file():
        return json.loads(path.read_text())
    from course_lib.vla.base import load_metadata, load_model_config

    metadata = load_metadata(folder)
    if "chunk_size" not in metadata:
        raise FileNotFoundError(
            f"{folder} has no {RUN_FILE} and its metadata has no chunk_size, so the policy cannot know how many "
            "actions it predicts. Load a folder written by course_lib.vla.train (a run's best/ or last/).")
    return {"max_text_tokens": load_model_config(folder).max_text_tokens, **metadata}
