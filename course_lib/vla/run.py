"""One VLA training run's state and step: frames, model, head, optimizer, validation, checkpoints.

:func:`course_lib.vla.train.train_vla` drives a :class:`Run`: ``train_step`` until the steps (or the time
budget) run out, ``evaluate_and_checkpoint`` every ``eval_every`` steps. Building the run decides what is
trained: a fresh base (``pretrain``/``scratch``), a loaded one (``full``), or LoRA adapters on it (``lora``);
a run folder with ``last/`` resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import math
import statistics
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from course_lib.train import EarlyStopping
from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.augment import random_shift
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.checkpoints import (CONFIG_FILE, PROGRESS_FILE, TRAINING_STATE_FILE, check_resumable, fresh_model,
                                       load_pretrained, resolve_run_folder, resumed_model, save_model)
from course_lib.vla.prompt import IGNORE_INDEX
from course_lib.vla.train_config import FRESH_REGIMES, VLATrainConfig, VLATrainResult, learning_rate

if TYPE_CHECKING:
    import torch

    from course_lib.vla.data import VLAFrames

log = logging.getLogger(__name__)


# ── Statistics ──────────────────────────────────────────────────────────────────────────────


def clipped_fraction(action_tok: ActionTokenizer, state_tok: ActionTokenizer, frames: VLAFrames,
                     indices: np.ndarray) -> float:
    """Share of the values that fall outside the tokenizers' [q01, q99] range and will be clipped.

    For a fresh model about 2 % by construction (the 1st and 99th percentiles); for fine-tuning it
    shows how far the new task strays from what the base saw. Tens of percent means the base's
    statistics do not fit this task: its actions collapse onto the edge bins.
    """
    action_tok.reset_clipped_count()
    state_tok.reset_clipped_count()
    action_tok.encode(frames.actions[indices])
    state_tok.encode(frames.states[indices])
    clipped = action_tok.clipped_count + state_tok.clipped_count
    action_tok.reset_clipped_count()
    state_tok.reset_clipped_count()
    return clipped / (2 * frames.actions[indices].size)


# ── Batches ─────────────────────────────────────────────────────────────────────────────────


def make_batch(run: Run, indices: np.ndarray, training: bool) -> dict[str, torch.Tensor]:
    """Prompts for these frames; with the token head also their action tokens as labels (OFT needs none).

    Training batches get the random shifts (``augment``) and the state dropout; validation batches show the
    state exactly as the policy will (never, for a run with ``state_dropout=1``).
    """
    from course_lib.vla.prompt import build_batch

    images = run.frames.images[indices]
    if training and run.config.augment:
        images = random_shift(images, run.rng)
    actions = None if run.head is not None else run.chunks[indices]
    dropout = run.config.state_dropout if training else float(run.config.state_dropout >= 1)
    hide = np.full(len(indices), dropout >= 1) if dropout in (0, 1) else run.rng.random(len(indices)) < dropout
    return build_batch(run.processor, run.state_tok, run.action_tok, images, run.frames.instructions(indices),
                       run.frames.states[indices], actions, run.model_config.max_text_tokens, hide)


def action_loss(run: Run, batch: dict[str, torch.Tensor], indices: np.ndarray) -> torch.Tensor:
    """Cross-entropy on the action tokens, or OFT's L1 on the continuous chunk (reading the cube's place, noised,
    when the run looks first)."""
    if run.head is None:
        return run.model(**batch).loss
    from course_lib.vla.look_first import training_cue
    from course_lib.vla.oft import l1_loss

    cue = None
    if run.config.look_first:
        cue = training_cue(run.frames.cube_xy[indices], run.rng, run.config.look_first_noise_mm)
    return l1_loss(run.model, run.head, batch, run.chunks[indices], run.action_tok,
                   run.processor.tokenizer.pad_token_id, cue)


def question_batch(run: Run, indices: np.ndarray) -> dict[str, torch.Tensor]:
    """"Where is the <colour> cube?" for these frames, answered with the recorded position (no shift: exact labels)."""
    from course_lib.vla.questions import build_question_batch, colour_of

    colours = [colour_of(task) for task in run.frames.instructions(indices)]
    return build_question_batch(run.processor, run.frames.images[indices], colours, run.frames.cube_xy[indices])


def validation_subset(val_idx: np.ndarray, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` validation frames spread evenly over the held-out episodes (evals stay cheap)."""
    if len(val_idx) <= max_frames:
        return val_idx
    return val_idx[np.linspace(0, len(val_idx) - 1, max_frames).round().astype(int)]


# ── The run ─────────────────────────────────────────────────────────────────────────────────


def action_head(config: VLATrainConfig, model, last: Path):
    """The OFT head of a run (resumed, the base's, or new), or None for token decoding."""
    from course_lib.vla.look_first import CUE_DIM
    from course_lib.vla.oft import load_head, new_head, with_cue

    if config.head != "oft":
        return None
    if (last / TRAINING_STATE_FILE).is_file():
        return load_head(last)
    base_head = None if config.base_dir is None else load_head(resolve_run_folder(config.base_dir))
    head = base_head or new_head(model)
    return with_cue(head, CUE_DIM) if config.look_first else head


def keep_frozen_norms_still(model: torch.nn.Module) -> None:
    """Put every batch-norm layer whose weights are frozen into eval mode.

    ``model.train()`` makes batch norm update its running statistics from each batch even when its weights
    do not train: under LoRA the frozen ResNet tower would drift from the statistics the base learnt with
    and see the new task's frames differently. Frozen means frozen, statistics included.
    """
    import torch

    for module in model.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm) and not any(
                parameter.requires_grad for parameter in module.parameters()):
            module.eval()


class Run:
    """Everything a training run holds: frames, model, optimizer, and where it stands."""

    def __init__(self, config: VLATrainConfig, progress: bool):
        import torch

        from course_lib.vla.base import count_parameters
        from course_lib.vla.data import action_chunks, load_frames, split_by_episode

        self.config = config
        if config.threads:
            torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        check_resumable(config)
        self.model_config = self.architecture()
        self.frames = load_frames(config.dataset_roots, self.model_config.image_shape, config.camera,
                                  config.frame_cache, progress)
        self.train_idx, val_idx = split_by_episode(self.frames, config.val_fraction, config.seed)
        if not len(val_idx):
            raise ValueError(
                f"No validation episode: every task in {[str(r) for r in config.dataset_roots]} has a single "
                "episode. Record at least 2 episodes per task (about 10 gives a useful validation loss).")
        self.val_idx = validation_subset(val_idx, config.max_val_frames)
        if config.look_first and not np.isfinite(self.frames.cube_xy).all():
            raise ValueError(
                "look_first trains the head on the recorded cube position, but some frames of "
                f"{[str(r) for r in config.dataset_roots]} do not store it. Record them in the simulator with "
                "privileged_state=True (observation.environment_state), or train without --look-first.")
        self.chunks = action_chunks(self.frames, config.chunk_size)
        self.step, self.stopper = 0, EarlyStopping(patience=config.patience)
        self.train_losses: list[tuple[int, float]] = []
        self.val_l1: list[tuple[int, float]] = []
        last = config.output_dir / "last"
        if (last / TRAINING_STATE_FILE).is_file():
            self.model, self.processor, self.action_tok, self.state_tok = resumed_model(config, last)
        elif config.regime in FRESH_REGIMES:
            self.model, self.processor, self.action_tok, self.state_tok = fresh_model(config, self.frames, self.train_idx)
        else:
            self.model, self.processor, self.action_tok, self.state_tok = load_pretrained(config)
        self.head = action_head(config, self.model, last)
        self.clipped = clipped_fraction(self.action_tok, self.state_tok, self.frames, self.train_idx)
        self.question_idx, self.val_question_idx = self.question_frames(val_idx)
        self.val_where_mm: list[tuple[int, float]] = []
        self.trainable, self.total = count_parameters(self.model)
        self.optimizer = torch.optim.AdamW(self.trainable_parameters(), lr=config.lr, weight_decay=config.weight_decay)
        if (last / TRAINING_STATE_FILE).is_file():
            self.restore(last)
        config.output_dir.mkdir(parents=True, exist_ok=True)
        (config.output_dir / CONFIG_FILE).write_text(json.dumps(config.to_json(), indent=2))

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        """The model's unfrozen weights, and the OFT head's when there is one."""
        head = [] if self.head is None else list(self.head.parameters())
        return [p for p in self.model.parameters() if p.requires_grad] + head

    def question_frames(self, val_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Training and (at most 64) validation frames whose cube position is known, when questions are asked."""
        asks = self.config.regime == "pretrain" or self.config.look_first
        if not asks or self.config.question_weight <= 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        known = np.isfinite(self.frames.cube_xy).all(axis=1)
        return self.train_idx[known[self.train_idx]], validation_subset(val_idx[known[val_idx]], 64)

    def architecture(self) -> BaseModelConfig:
        """The model's sizes (image size, prompt length): the fresh config's, or the loaded base's."""
        from course_lib.vla.base import load_model_config

        if self.config.init_dir is not None:
            return load_model_config(resolve_run_folder(self.config.init_dir))
        if self.config.regime in FRESH_REGIMES:
            return self.config.model
        return load_model_config(resolve_run_folder(self.config.base_dir))

    def restore(self, last: Path) -> None:
        """Continue where ``last/`` stopped: optimizer moments, step, curves, early-stopping state."""
        import torch

        state = torch.load(last / TRAINING_STATE_FILE, weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
        saved = json.loads((self.config.output_dir / PROGRESS_FILE).read_text())
        self.rng.bit_generator.state = saved["numpy_rng"]
        kept = lambda curve: [(int(s), float(v)) for s, v in curve if s <= self.step]  # noqa: E731
        self.train_losses, self.val_l1 = kept(saved["train_losses"]), kept(saved["val_l1_deg"])
        self.val_where_mm = kept(saved.get("val_where_mm", []))
        self.stopper = EarlyStopping(patience=self.config.patience, best_loss=saved["best_val_loss"],
                                     best_step=saved["best_step"],
                                     evals_without_improvement=saved["evals_without_improvement"],
                                     history=kept(saved["val_losses"]))
        log.info("Resuming %s at step %d.", self.config.output_dir, self.step)

    def train_step(self) -> float:
        """One AdamW step on a random batch of training frames; returns the loss."""
        import torch

        self.model.train()
        keep_frozen_norms_still(self.model)
        indices = self.rng.choice(self.train_idx, size=self.config.batch_size)
        batch = make_batch(self, indices, training=True)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.step, self.config)
        if self.head is not None:
            self.head.train()
        loss = action_loss(self, batch, indices)
        if len(self.question_idx):
            questions = self.rng.choice(self.question_idx, size=self.config.batch_size)
            loss = loss + self.config.question_weight * self.model(**question_batch(self, questions)).loss
        if not torch.isfinite(loss):
            return loss.item()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.trainable_parameters(), self.config.grad_clip_norm)
        self.optimizer.step()
        self.step += 1
        return loss.detach().item()

    def evaluate(self) -> tuple[float, float]:
        """(Mean action-token cross-entropy, mean absolute action error) over the validation subset.

        Teacher-forced: each token is predicted from the true tokens before it, the same quantity
        the training loss measures. The error decodes the argmax among the action tokens only.
        With the OFT head: (its L1 loss, the error of its one-pass chunk).
        """
        import torch

        if self.head is not None:
            return self.evaluate_oft()
        self.model.eval()
        first, last = self.action_tok.token_range
        total_loss, total_tokens, errors = 0.0, 0, []
        with torch.no_grad():
            for start in range(0, len(self.val_idx), self.config.batch_size):
                indices = self.val_idx[start:start + self.config.batch_size]
                batch = make_batch(self, indices, training=False)
                logits = self.model(**batch).logits[:, :-1].float()
                labels = batch["labels"][:, 1:]
                scored = labels != IGNORE_INDEX
                total_loss += float(torch.nn.functional.cross_entropy(logits[scored], labels[scored], reduction="sum"))
                total_tokens += int(scored.sum())
                is_action = (labels >= first) & (labels <= last)
                predicted = logits[..., first:last + 1].argmax(-1) + first
                tokens = predicted[is_action].reshape(len(indices), self.config.chunk_size, -1).numpy()
                errors.append(np.abs(self.action_tok.decode(tokens) - self.chunks[indices]).mean(axis=(1, 2)))
        return total_loss / total_tokens, float(np.concatenate(errors).mean())

    def evaluate_oft(self) -> tuple[float, float]:
        """OFT's validation: the chunk as a policy makes it, a look-first one reading the model's own answer."""
        from course_lib.vla.look_first import answered_cue
        from course_lib.vla.oft import generate_chunk, normalise

        losses, errors = [], []
        for start in range(0, len(self.val_idx), self.config.batch_size):
            indices = self.val_idx[start:start + self.config.batch_size]
            cue = None
            if self.config.look_first:
                cue = answered_cue(self.model, self.processor, self.frames.images[indices],
                                   self.frames.instructions(indices))
            chunks = generate_chunk(self.model, self.head, make_batch(self, indices, training=False),
                                    self.config.chunk_size, self.processor.tokenizer.pad_token_id, self.action_tok, cue)
            target = self.chunks[indices]
            losses.append(np.abs(normalise(self.action_tok, chunks) - normalise(self.action_tok, target)).mean(axis=(1, 2)))
            errors.append(np.abs(chunks - target).mean(axis=(1, 2)))
        return float(np.concatenate(losses).mean()), float(np.concatenate(errors).mean())

    def where_error_mm(self) -> float:
        """Mean distance (mm) between where the model says the named cube is and where it is."""
        from course_lib.vla.questions import ask_where, colour_of

        indices = self.val_question_idx
        colours = [colour_of(task) for task in self.frames.instructions(indices)]
        answers = ask_where(self.model, self.processor, self.frames.images[indices], colours)
        return float(1000 * np.linalg.norm(answers - self.frames.cube_xy[indices], axis=1).mean())

    def evaluate_and_checkpoint(self) -> None:
        val_loss, val_l1 = self.evaluate()
        self.val_l1.append((self.step, val_l1))
        if len(self.val_question_idx):
            self.val_where_mm.append((self.step, self.where_error_mm()))
        if self.stopper.update(self.step, val_loss):
            self.save("best")
        self.checkpoint()

    def save(self, name: str, training_state: dict | None = None) -> None:
        save_model(self.config.output_dir / name, self.config, self.model_config, self.model, self.processor,
                   self.action_tok, self.state_tok, self.step, training_state, self.head)

    def checkpoint(self) -> None:
        """``last/`` with the optimizer state, then ``progress.json``: what a resume needs."""
        import torch

        self.save("last", {"optimizer": self.optimizer.state_dict(), "step": self.step,
                           "torch_rng": torch.get_rng_state()})
        progress = {"step": self.step, "train_losses": self.train_losses, "val_losses": self.stopper.history,
                    "val_l1_deg": self.val_l1, "val_where_mm": self.val_where_mm, "best_step": self.stopper.best_step,
                    "best_val_loss": self.stopper.best_loss,
                    "evals_without_improvement": self.stopper.evals_without_improvement,
                    "numpy_rng": self.rng.bit_generator.state}
        (self.config.output_dir / PROGRESS_FILE).write_text(json.dumps(progress, indent=2))

    def result(self, stop_reason: str, wall_s: float, step_times: list[float], message: str) -> VLATrainResult:
        return VLATrainResult(
            output_dir=self.config.output_dir, regime=self.config.regime, train_losses=list(self.train_losses),
            val_losses=list(self.stopper.history), val_l1_deg=list(self.val_l1), val_where_mm=list(self.val_where_mm),
            best_step=self.stopper.best_step,
            best_val_loss=self.stopper.best_loss, final_step=self.step, stop_reason=stop_reason, wall_s=wall_s,
            step_ms=1000 * statistics.median(step_times) if step_times else math.nan,
            trainable_params=self.trainable, total_params=self.total, clipped_fraction=self.clipped,
            message=message)
