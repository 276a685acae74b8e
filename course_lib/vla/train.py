"""Train a small LLaVA-style VLA the OpenVLA way: pretrain a base, then fine-tune it with LoRA.

One loop, four regimes, so the comparison the course makes is fair (same data pipeline, same
validation, same stopping rule):

* ``pretrain`` — build a fresh base and train every weight on the pretraining tasks (one
  instruction per cube colour). Its tokenizers take the statistics of these frames.
* ``scratch`` — the same fresh architecture trained only on the few held-out demonstrations:
  the baseline that shows what pretraining bought.
* ``full`` — load ``base_dir`` and train every weight on the new demonstrations.
* ``lora`` — load ``base_dir``, add LoRA adapters and train only them.

``full`` and ``lora`` **reuse the base's tokenizers**: the new demonstrations are encoded with the
statistics the base learned its tokens with (a token must keep meaning the same joint angle).
Values outside that range are clipped, and the count is reported.

Around the loop, the course's habits (see :mod:`course_lib.train`): an episode-level validation
split stratified by task, a validation loss every ``eval_every`` steps, early stopping, the best
model kept in ``best/`` and the latest in ``last/``, resume after an interruption (weights,
optimizer and step), a refusal to resume with a different config, and a clean stop when the loss
turns NaN or when a notebook's time budget (``max_minutes``) runs out.

Command line::

    python -m course_lib.vla.train --regime pretrain --datasets workspace/datasets/so100_sim_vla_pretrain_workshop \\
        --output-dir workspace/checkpoints/my_base --steps 5000 --lr 5e-4 --threads 1
    python -m course_lib.vla.train --regime lora --datasets workspace/datasets/so100_sim_vla_green_n25_workshop \\
        --base-dir data/vla_base --output-dir workspace/checkpoints/my_lora --steps 1000 --lr 1e-3

(``python -m course_lib.vla.study`` runs the course's own runs with these settings.)
"""

from __future__ import annotations

import json
import logging
import math
import statistics
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from course_lib import cli
from course_lib.train import EarlyStopping
from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.checkpoints import (CONFIG_FILE, FRESH_REGIMES, PROGRESS_FILE, TRAINING_STATE_FILE,
                                       check_resumable, fresh_model, load_pretrained, resolve_run_folder,
                                       resumed_model, save_model)
from course_lib.vla.lora import LoraSettings
from course_lib.vla.oft import HEADS
from course_lib.vla.prompt import IGNORE_INDEX

if TYPE_CHECKING:
    import torch

    from course_lib.vla.data import VLAFrames

log = logging.getLogger(__name__)

Regime = Literal["pretrain", "scratch", "full", "lora"]
REGIMES: tuple[str, ...] = ("pretrain", "scratch", "full", "lora")
MAX_SHIFT_PX = 4


# ── Configuration ───────────────────────────────────────────────────────────────────────────


@dataclass
class VLATrainConfig:
    """One VLA training run; ``regime`` says what is built or loaded and what is trained."""

    output_dir: Path
    regime: Regime
    dataset_roots: list[Path]
    base_dir: Path | None = None
    """The pretrained base (a ``best/`` folder or a run folder) for ``full`` and ``lora``."""
    init_dir: Path | None = None
    """``pretrain`` only: start from this VLM-stage checkpoint (:mod:`course_lib.vla.vlm`) instead of random
    weights, as OpenVLA starts from a pretrained VLM. Its architecture replaces ``model``."""
    model: BaseModelConfig = field(default_factory=BaseModelConfig)
    """Architecture of a fresh model (``pretrain``/``scratch``); ignored when loading ``base_dir``."""
    chunk_size: int = 10
    """Actions predicted per call: 10 × 6 = 60 action tokens."""
    state_dropout: float = 0.0
    """Share of training prompts whose joint state is hidden (:func:`course_lib.vla.prompt.build_batch`):
    0 shows it always, 1 never (then the policy never shows it either, as OpenVLA's prompt has no state)."""
    head: str = "tokens"
    """How actions come out: ``"tokens"`` (OpenVLA: 256 bins as tokens, decoded one by one) or ``"oft"``
    (OpenVLA-OFT: the whole chunk in one pass through a continuous head, L1 loss; :mod:`course_lib.vla.oft`)."""
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.0
    steps: int = 3000
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    grad_clip_norm: float = 1.0
    eval_every: int = 200
    patience: int = 5
    """Evaluations without a better validation loss before stopping early."""
    max_minutes: float | None = None
    """Stop cleanly (evaluated and saved) after this much wall time: a notebook's budget."""
    lora: LoraSettings = field(default_factory=LoraSettings)
    augment: bool = True
    """Random shifts of up to ±4 px: cheap, and the camera never sits exactly where it did."""
    question_weight: float = 0.5
    """Pretraining only: weight of the "where is the <colour> cube?" loss (course_lib.vla.questions), asked on
    a second batch each step when the dataset stores the cube's position. 0 turns the questions off."""
    val_fraction: float = 0.1
    max_val_frames: int = 512
    camera: str = "front"
    seed: int = 0
    threads: int | None = None
    cache_dir: Path | None = None
    """Where decoded frames are cached (``None``: ``<output_dir>/../frame_cache``)."""

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        self.dataset_roots = [Path(root) for root in self.dataset_roots]
        self.base_dir = None if self.base_dir is None else Path(self.base_dir)
        self.init_dir = None if self.init_dir is None else Path(self.init_dir)
        self.cache_dir = None if self.cache_dir is None else Path(self.cache_dir)
        self.validate()

    def validate(self) -> None:
        """Refuse settings that cannot work, naming the option to change."""
        if self.regime not in REGIMES:
            raise ValueError(f"Unknown regime {self.regime!r}; choose one of {', '.join(REGIMES)}.")
        if self.head not in HEADS:
            raise ValueError(f"Unknown head {self.head!r}; choose one of {', '.join(HEADS)}.")
        if self.regime not in FRESH_REGIMES and self.base_dir is None:
            raise ValueError(f"The {self.regime} regime fine-tunes a pretrained base: pass --base-dir "
                             "(base_dir=) pointing at a pretraining run's best/ folder.")
        if self.regime in FRESH_REGIMES and self.base_dir is not None:
            raise ValueError(f"The {self.regime} regime builds a fresh model and would ignore base_dir; drop "
                             "--base-dir, or choose --regime full or lora to fine-tune that base.")
        if self.init_dir is not None and self.regime != "pretrain":
            raise ValueError(f"init_dir (--init-dir) starts a pretraining run from a VLM stage; the {self.regime} "
                             "regime does not take it.")
        if not self.dataset_roots:
            raise ValueError("No dataset given: pass --datasets with at least one LeRobot dataset folder.")
        for name in ("chunk_size", "batch_size", "steps", "eval_every", "patience", "max_val_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}.")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}.")
        if not 0 <= self.state_dropout <= 1:
            raise ValueError(f"state_dropout must be between 0 and 1, got {self.state_dropout}.")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ValueError(f"max_minutes must be positive (or None for no limit), got {self.max_minutes}.")

    @property
    def frame_cache(self) -> Path:
        return self.cache_dir or self.output_dir.parent / "frame_cache"

    def to_json(self) -> dict[str, Any]:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(model=self.model.to_dict(), lora=asdict(self.lora))
        return json.loads(json.dumps(values, default=str))  # paths → strings, tuples → lists


@dataclass
class VLATrainResult:
    """What a run produced: the curves, the best step, and how fast it went."""

    output_dir: Path
    regime: str
    train_losses: list[tuple[int, float]]
    val_losses: list[tuple[int, float]]
    val_l1_deg: list[tuple[int, float]]
    """Mean absolute error of the argmax action tokens (teacher-forced), in LeRobot units: degrees for
    the joints, % open for the gripper."""
    best_step: int | None
    best_val_loss: float
    final_step: int
    stop_reason: str
    """``"finished"``, ``"early_stopping"``, ``"time_budget"`` or ``"nan_loss"``."""
    wall_s: float
    step_ms: float
    """Median wall time of one training step in this call (evaluations excluded)."""
    trainable_params: int
    total_params: int
    clipped_fraction: float = 0.0
    """Share of the training values (actions and states) outside the tokenizers' range (clipped)."""
    val_where_mm: list[tuple[int, float]] = field(default_factory=list)
    """Pretraining with questions: mean error (mm) of the model's answer to "where is the named cube?"."""
    message: str = ""

    @property
    def best_dir(self) -> Path:
        return self.output_dir / "best"

    def __str__(self) -> str:
        best = "no evaluation yet" if self.best_step is None else (
            f"best step {self.best_step} (val loss {self.best_val_loss:.4f}, "
            f"L1 {dict(self.val_l1_deg).get(self.best_step, math.nan):.2f})")
        return (f"{self.regime}: {self.stop_reason} at step {self.final_step} after {self.wall_s / 60:.1f} min "
                f"({self.step_ms:.0f} ms/step); {best}; trainable {self.trainable_params:,} of "
                f"{self.total_params:,} params; kept: {self.best_dir}" + (f"\n{self.message}" if self.message else ""))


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


def random_shift(images: np.ndarray, rng: np.random.Generator, max_shift: int = MAX_SHIFT_PX) -> np.ndarray:
    """Shift each image by up to ``max_shift`` pixels each way, repeating the border (DrQ's augmentation)."""
    n, height, width, _ = images.shape
    padded = np.pad(images, ((0, 0), (max_shift, max_shift), (max_shift, max_shift), (0, 0)), mode="edge")
    offsets = rng.integers(0, 2 * max_shift + 1, size=(n, 2))
    return np.stack([padded[i, dy:dy + height, dx:dx + width] for i, (dy, dx) in enumerate(offsets)])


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
    """Cross-entropy on the action tokens, or OFT's L1 on the continuous chunk."""
    if run.head is None:
        return run.model(**batch).loss
    from course_lib.vla.oft import l1_loss

    return l1_loss(run.model, run.head, batch, run.chunks[indices], run.action_tok, run.processor.tokenizer.pad_token_id)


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
    from course_lib.vla.oft import load_head, new_head

    if config.head != "oft":
        return None
    if (last / TRAINING_STATE_FILE).is_file():
        return load_head(last)
    base_head = None if config.base_dir is None else load_head(resolve_run_folder(config.base_dir))
    return base_head or new_head(model)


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


def learning_rate(step: int, config: VLATrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``final_lr_fraction`` × lr at the last step."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps))
    floor = config.final_lr_fraction
    return config.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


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
        self.frames = load_frames(config.dataset_roots, self.model_config.image_size, config.camera,
                                  config.frame_cache, progress)
        self.train_idx, val_idx = split_by_episode(self.frames, config.val_fraction, config.seed)
        if not len(val_idx):
            raise ValueError(
                f"No validation episode: every task in {[str(r) for r in config.dataset_roots]} has a single "
                "episode. Record at least 2 episodes per task (about 10 gives a useful validation loss).")
        self.val_idx = validation_subset(val_idx, config.max_val_frames)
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
        if self.config.regime != "pretrain" or self.config.question_weight <= 0:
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
        from course_lib.vla.oft import generate_chunk, normalise

        losses, errors = [], []
        for start in range(0, len(self.val_idx), self.config.batch_size):
            indices = self.val_idx[start:start + self.config.batch_size]
            chunks = generate_chunk(self.model, self.head, make_batch(self, indices, training=False),
                                    self.config.chunk_size, self.processor.tokenizer.pad_token_id, self.action_tok)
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


def nan_message(step: int, config: VLATrainConfig) -> str:
    return (f"The loss became NaN/inf at step {step + 1}; training stopped and the last checkpoint "
            f"({config.output_dir / 'last'}) was kept. Lower the learning rate (now {config.lr:g}, try "
            f"{config.lr / 3:g}) and train again in a new --output-dir.")


def train_vla(config: VLATrainConfig, progress: bool = True) -> VLATrainResult:
    """Train, validate every ``eval_every`` steps, keep the best model, stop early or on time.

    Calling it again with the same config continues from ``output_dir/last``.
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    run = Run(config, progress)
    deadline = None if config.max_minutes is None else start + 60 * config.max_minutes
    stop_reason, message, step_times = "finished", "", []
    if run.stopper.should_stop and run.step < config.steps:  # a rerun of a run that had already stopped
        return run.result("early_stopping", 0.0, step_times, "This run had already stopped early.")
    if run.clipped > 0.05:
        log.warning("%.1f %% of the training values lie outside the tokenizers' range and are clipped.",
                    100 * run.clipped)
    bar = tqdm(total=config.steps, initial=run.step, desc=f"{config.regime}", disable=not progress)
    while run.step < config.steps:
        step_start = time.perf_counter()
        loss = run.train_step()
        if not math.isfinite(loss):
            stop_reason, message = "nan_loss", nan_message(run.step, config)
            log.error(message)
            break
        step_times.append(time.perf_counter() - step_start)
        run.train_losses.append((run.step, loss))
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}", best_val=f"{run.stopper.best_loss:.3f}",
                        **({"where_mm": f"{run.val_where_mm[-1][1]:.0f}"} if run.val_where_mm else {}))
        out_of_time = deadline is not None and time.perf_counter() > deadline
        if run.step % config.eval_every == 0 or run.step == config.steps or out_of_time:
            run.evaluate_and_checkpoint()
            if run.stopper.should_stop and run.step < config.steps:
                stop_reason = "early_stopping"
                message = f"No better validation loss for {config.patience} evaluations; best at step {run.stopper.best_step}."
                break
        if out_of_time:
            stop_reason = "time_budget"
            message = f"Stopped after {config.max_minutes:g} min; run again with the same settings to continue."
            break
    bar.close()
    return run.result(stop_reason, time.perf_counter() - start, step_times, message)


# ── Command line ────────────────────────────────────────────────────────────────────────────


def parse_args(argv: list[str] | None = None) -> VLATrainConfig:
    parser = cli.parser("Pretrain or fine-tune the course's small VLA on local LeRobot datasets.",
                        prog="python -m course_lib.vla.train")
    parser.add_argument("--regime", choices=REGIMES, required=True)
    parser.add_argument("--datasets", type=Path, nargs="+", required=True, help="LeRobot dataset folders")
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--base-dir", type=Path, help="the pretrained base, for --regime full or lora")
    parser.add_argument("--init-dir", type=Path, help="--regime pretrain: start from this VLM-stage checkpoint")
    parser.add_argument("--cache-dir", type=Path, help="where decoded frames are cached")
    parser.add_argument("--tiny", action="store_true", help="the tiny test architecture (BaseModelConfig.tiny())")
    parser.add_argument("--vision-tower", choices=["resnet", "vit"], default="resnet", help="a fresh model's tower")
    parser.add_argument("--no-augment", action="store_true", help="no random image shifts")
    parser.add_argument("--lora-r", type=cli.at_least(1), help=f"LoRA rank (default {LoraSettings.r})")
    parser.add_argument("--lora-targets", choices=["attention", "all-linear"], help="layers that get adapters")
    parser.add_argument("--camera", help="camera the model sees (default front)")
    parser.add_argument("--head", choices=HEADS, help="tokens (OpenVLA) or oft (OpenVLA-OFT's parallel L1 head)")
    positive, counts = cli.at_least(1), cli.at_least(0)
    for name, kind in (("steps", positive), ("batch-size", positive), ("chunk-size", positive), ("lr", float),
                       ("state-dropout", float),
                       ("weight-decay", float), ("warmup-steps", counts), ("eval-every", positive),
                       ("patience", positive), ("max-minutes", float), ("seed", int), ("threads", positive),
                       ("question-weight", float)):
        parser.add_argument(f"--{name}", type=kind)
    args = vars(parser.parse_args(argv))
    del args["traceback"]  # cli.run handles it
    tower = args.pop("vision_tower")
    model = BaseModelConfig.tiny(tower) if args.pop("tiny") else BaseModelConfig(vision_tower=tower)
    augment = not args.pop("no_augment")
    lora_options = {name: args.pop(f"lora_{name}") for name in ("r", "targets")}
    lora = replace(LoraSettings(), **{name: value for name, value in lora_options.items() if value is not None})
    overrides = {name: value for name, value in args.items() if value is not None}
    overrides["dataset_roots"] = overrides.pop("datasets")
    return VLATrainConfig(model=model, augment=augment, lora=lora, **overrides)


def _main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("course_lib").setLevel(logging.INFO)
    result = train_vla(parse_args(argv))
    print(result)
    return 1 if result.stop_reason == "nan_loss" else 0


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.vla.train --regime ... --datasets ... --output-dir ...``; errors print one line."""
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
