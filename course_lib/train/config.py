"""What one training run is: :class:`TrainConfig`, the features a policy may read, and the presets.

A config is frozen and saved next to the run's checkpoints, so a resumed run can be compared
with the one that started (see :mod:`course_lib.train.checkpoints`); ``preset`` gives the sizes
of a course scale (``smoke``, ``workshop``, ``full``) for one policy type.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from course_lib.config import SCALES, SIZES


PolicyType = Literal["act", "diffusion", "smolvla"]
RESUME_MAY_CHANGE = ("max_steps_this_run", "num_workers", "threads", "wandb", "device", "mixed_precision",
                     "output_dir")
"""Fields that do not change what is learned, so a resumed run may set them differently. ``output_dir``
is where the saved config was found, so it is the same run wherever the folder was copied to."""
INFERENCE_OPTIONS = ("n_action_steps", "temporal_ensemble_coeff")
"""``policy_options`` that only change how the trained policy acts (how many actions of each predicted
chunk run), not what it learns: a resumed run may set them differently."""
CAMERA_FEATURES = ("observation.state", "observation.images.front")
"""What a real robot has: joint state and a camera. The policy must find the cube in the image."""
PRIVILEGED_FEATURES = ("observation.state", "observation.environment_state")
"""Joint state plus the pose of the cube the task names (the simulator knows it): a teaching baseline
that isolates learning the motion from finding the cube."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Build it from a scale with :func:`preset`, then override what you study."""

    dataset_root: Path
    output_dir: Path
    policy: PolicyType = "act"
    repo_id: str | None = None
    features: tuple[str, ...] | None = None
    """Observation features the policy reads, e.g. ``("observation.state", "observation.images.front")``.
    ``None`` takes every observation feature of the dataset (LeRobot's behaviour)."""
    steps: int = 3000
    batch_size: int = 16
    lr: float = 1e-4
    """1e-4: from scratch, ACT's preset 1e-5 (meant for fine-tuning a pretrained backbone) barely moves."""
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    grad_clip_norm: float = 10.0
    eval_every: int = 250
    patience: int = 3
    val_fraction: float = 0.1
    min_val_frames: int = 30
    max_val_frames: int = 512
    """Validation frames per evaluation, spread evenly over the held-out episodes (keeps evals cheap)."""
    seed: int = 0
    num_workers: int = 0
    """0 on CPU: worker processes compete with the training step for the same few cores."""
    device: str = "auto"
    mixed_precision: Literal["no", "bf16", "fp16"] | None = None
    """``None`` lets ``accelerate launch --mixed_precision ...`` (or its saved config) decide."""
    image_transforms: bool = False
    """Augment the training frames as ``lerobot-train --dataset.image_transforms.enable=true`` does: each
    frame gets up to three of LeRobot's jitters (brightness, contrast, saturation, hue, sharpness, and a
    ±5° / ±5 % affine move), so the policy cannot lean on one exact light or camera pose. Validation
    frames are never augmented. Off by default: the workshop camera ACT trained with it for the same
    3000 steps scored 40/100 against 74/100 without (notebook 04)."""
    policy_options: dict[str, Any] = field(default_factory=dict)
    """Extra fields of LeRobot's ``ACTConfig`` / ``DiffusionConfig`` (``dim_model``, ``chunk_size``…)."""
    threads: int | None = None
    """Torch CPU threads; 1–2 on a shared laptop, where more threads contend and slow every step."""
    wandb: bool = False
    max_steps_this_run: int | None = None
    """Stop after this many steps in this call, with a checkpoint, to resume later; the schedule still
    spans ``steps``. (After a crash or kill, a rerun resumes from the last evaluation's checkpoint.)"""
    pretrained_path: Path | None = None
    """Start from a trained policy (a checkpoint's ``pretrained_model`` folder, or a hub id such as
    ``lerobot/smolvla_base``): ``lerobot-train --policy.path=...``. Its config is kept, except the
    ``policy_options`` given here; the normalisation statistics come from this run's dataset."""
    peft: dict[str, Any] | None = None
    """Train adapters instead of the weights: the fields of LeRobot's ``PeftConfig`` (``{"r": 16,
    "lora_alpha": 32}``; ``{}`` for the policy's defaults), as ``lerobot-train --peft.r=16``. Needs
    ``pretrained_path``: adapters on random weights learn nothing that transfers."""

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be a positive learning rate, got {self.lr}: LeRobot's cosine schedule divides "
                             "by it (for a policy that does not learn, train with steps=1 and a tiny lr such as 1e-12)")
        if self.peft is not None and self.pretrained_path is None:
            raise ValueError(
                "peft (LoRA) adapts a trained policy, but no pretrained_path was given: the frozen weights "
                "would be random. Pass pretrained_path=<run>/checkpoints/best/pretrained_model (with "
                "lerobot-train: --policy.path=...), or drop peft to train every weight.")

    def to_json(self) -> dict:
        values = asdict(self)
        values.update(dataset_root=str(self.dataset_root), output_dir=str(self.output_dir))
        if self.pretrained_path is not None:
            values["pretrained_path"] = str(self.pretrained_path)
        return json.loads(json.dumps(values))  # tuples → lists, as they come back from disk


def preset(
    scale: str, policy: PolicyType, dataset_root: Path, output_dir: Path, **overrides: Any
) -> TrainConfig:
    """The :class:`TrainConfig` of a course scale (``smoke`` | ``workshop`` | ``full``) for a policy."""
    if scale not in SIZES:
        raise ValueError(f"Unknown scale {scale!r}; choose one of {', '.join(SCALES)}.")
    sizes = SIZES[scale].train[policy]
    config = TrainConfig(
        dataset_root=Path(dataset_root), output_dir=Path(output_dir), policy=policy, steps=sizes.steps,
        batch_size=sizes.batch_size, eval_every=sizes.eval_every, warmup_steps=sizes.warmup_steps,
        policy_options=dict(sizes.policy_options),
    )
    options = {**config.policy_options, **overrides.pop("policy_options", {})}
    return replace(config, policy_options=options, **overrides)
