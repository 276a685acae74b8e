"""What a VLA training run is asked to do (:class:`VLATrainConfig`), what it reports (:class:`VLATrainResult`),
and the learning-rate schedule the VLA runs and the VLM stage share.

The settings live apart from the loop so that the checkpoints (which save and compare them) and the VLM
stage (which shares the schedule and the resume check) read them without importing the training run.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Protocol

from course_lib.checks import require_at_least
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.lora import LoraSettings
from course_lib.vla.oft import HEADS

Regime = Literal["pretrain", "scratch", "full", "lora"]
REGIMES: tuple[str, ...] = ("pretrain", "scratch", "full", "lora")
FRESH_REGIMES = ("pretrain", "scratch")
"""Regimes that build a new model (and new tokenizers) instead of loading ``base_dir``."""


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
    look_first: bool = False
    """OFT head only: the model first answers where the named cube is and the head reads that place beside
    the action positions (:mod:`course_lib.vla.look_first`). Needs datasets that store the cube's position
    (the simulator's ``privileged_state``); the "where" questions are then asked in every regime."""
    look_first_noise_mm: float = 8.0
    """Noise added to the recorded place the head reads in training: about the model's own answer error."""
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
    """Pretraining (and any look-first run): weight of the "where is the <colour> cube?" loss
    (:mod:`course_lib.vla.questions`), asked on a second batch each step when the dataset stores the cube's
    position. 0 turns the questions off."""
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
        if self.look_first and self.head != "oft":
            raise ValueError("look_first feeds the cube's place to the OFT head; add --head oft (head='oft').")
        if self.look_first_noise_mm < 0:
            raise ValueError(f"look_first_noise_mm must be 0 or more, got {self.look_first_noise_mm}.")
        if not self.dataset_roots:
            raise ValueError("No dataset given: pass --datasets with at least one LeRobot dataset folder.")
        require_at_least(self, ("chunk_size", "batch_size", "steps", "eval_every", "patience", "max_val_frames"))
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


# ── Schedule and resume ─────────────────────────────────────────────────────────────────────


class Schedule(Protocol):
    """What the learning-rate schedule reads from a run's settings (a VLA run's or the VLM stage's)."""

    lr: float
    steps: int
    warmup_steps: int
    final_lr_fraction: float


def learning_rate(step: int, config: Schedule) -> float:
    """Linear warm-up, then cosine decay to ``final_lr_fraction`` × lr at the last step."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps))
    floor = config.final_lr_fraction
    return config.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def saved_with_defaults(saved_path: Path, defaults: dict) -> dict:
    """The settings saved at ``saved_path``, with any setting added since (nested ones too) at its default.

    A run saved by an older course version lacks those settings; taking the defaults lets it resume as long
    as it would have learned the same thing. The VLA trainer and the VLM stage both check resumes with it.
    """
    saved = {**defaults, **json.loads(Path(saved_path).read_text())}
    for name, value in defaults.items():  # nested settings (the model's sizes, LoRA's) gain fields too
        if isinstance(value, dict) and isinstance(saved[name], dict):
            saved[name] = {**value, **saved[name]}
    return saved
