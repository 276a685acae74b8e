"""Train an ACT or Diffusion policy on a recorded dataset, with the habits that make results trustworthy.

Everything heavy comes from LeRobot: the policy classes (``make_policy``), the normalising
pre/post-processors (``make_pre_post_processors``), the AdamW optimizer and cosine-with-warm-up
scheduler configs, the training step (``update_policy`` from ``lerobot-train``), the episode-aware
sampler and the checkpoint layout (``save_checkpoint`` / ``load_training_state``). What this module
adds is what a course needs around them:

* an **episode-level validation split** (saved next to the dataset by :mod:`course_lib.datasets`)
  and a validation loss every ``eval_every`` steps, because the training loss alone cannot tell
  memorising from learning;
* **early stopping** after ``patience`` evaluations without improvement, and the **best**
  checkpoint (lowest validation loss) linked as ``checkpoints/best``, not merely the last one;
* **resume** after an interruption: run the same command again and training continues at the
  saved step; a different config is refused, naming the fields that differ;
* clear errors for a dataset that lacks a feature the policy wants, for a validation split that is
  empty or too small, and a stop (keeping the last good checkpoint) when the loss turns NaN;
* TensorBoard logs (train/val loss, learning rate, gradient norm) in ``<output_dir>/tensorboard``,
  W&B only when asked for (``--wandb``).

Command line (one process, CPU or one GPU)::

    python -m course_lib.train --dataset-root workspace/datasets/pick_red --policy act \\
        --scale workshop --output-dir workspace/checkpoints/act_pick_red

The same entry point runs under Hugging Face Accelerate, which handles device placement, DDP and
mixed precision::

    accelerate launch --num_processes 1 -m course_lib.train --dataset-root ... --policy act
    accelerate launch --multi_gpu --num_processes 4 --mixed_precision bf16 \\
        -m course_lib.train --dataset-root ... --policy act --scale full

With N processes every step sees N × ``batch_size`` samples; only the main process logs and writes
checkpoints.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import shutil
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from course_lib import cli
from course_lib.config import SCALES, SIZES

if TYPE_CHECKING:
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.logging_utils import MetricsTracker

    from course_lib.datasets import Split

# LeRobot and torch are imported inside the functions that use them: importing them takes 10-15 s,
# which `python -m course_lib.train --help` or a mistyped option should not wait for.

log = logging.getLogger(__name__)

PolicyType = Literal["act", "diffusion", "smolvla"]
BEST_CHECKPOINT_LINK = "best"
COURSE_CONFIG_FILE = "course_train_config.json"
PROGRESS_FILE = "course_progress.json"
GRAD_SPIKE_FACTOR = 10.0
"""A gradient norm this many times the median of the last ``GRAD_NORM_WINDOW`` steps is worth a warning.

Not a fixed threshold: ACT trained from scratch at lr 1e-4 has norms (before clipping) of ≈ 500 at
step 1 and still 10-25 after 300 steps while its loss falls steadily, so clipping at 10 is active
nearly every step, and harmless (Adam's step barely depends on the gradient's scale). What signals
trouble is a sudden jump compared with the run's own recent norms."""
GRAD_NORM_WINDOW = 100
RESUME_MAY_CHANGE = ("max_steps_this_run", "num_workers", "threads", "wandb", "device", "mixed_precision",
                     "output_dir")
"""Fields that do not change what is learned, so a resumed run may set them differently. ``output_dir``
is where the saved config was found, so it is the same run wherever the folder was copied to."""
INFERENCE_OPTIONS = ("n_action_steps", "temporal_ensemble_coeff")
"""``policy_options`` that only change how the trained policy acts (how many actions of each predicted
chunk run), not what it learns: a resumed run may set them differently."""


# ── Configuration ───────────────────────────────────────────────────────────────────────────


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


# ── Early stopping ──────────────────────────────────────────────────────────────────────────


@dataclass
class EarlyStopping:
    """Remembers the best validation loss and says when ``patience`` evaluations brought nothing better."""

    patience: int = 3
    min_delta: float = 0.0
    best_loss: float = math.inf
    best_step: int | None = None
    evals_without_improvement: int = 0
    history: list[tuple[int, float]] = field(default_factory=list)

    def update(self, step: int, val_loss: float) -> bool:
        """Record one evaluation; return True when this one is the new best."""
        self.history.append((step, val_loss))
        if val_loss < self.best_loss - self.min_delta:
            self.best_loss, self.best_step, self.evals_without_improvement = val_loss, step, 0
            return True
        self.evals_without_improvement += 1
        return False

    @property
    def should_stop(self) -> bool:
        return self.evals_without_improvement >= self.patience


@dataclass
class TrainResult:
    """What a run produced: where the best model is, and the curves to look at."""

    output_dir: Path
    best_checkpoint: Path | None
    best_step: int | None
    best_val_loss: float
    final_step: int
    stop_reason: str
    """``"finished"``, ``"early_stopping"``, ``"paused"`` (``max_steps_this_run``) or ``"nan_loss"``."""
    train_losses: list[tuple[int, float]]
    """(step, action loss): the part of the training loss that the validation loss also measures."""
    val_losses: list[tuple[int, float]]
    wall_s: float
    message: str = ""
    trainable_params: int = 0
    """Parameters the optimizer updates: all of them, or only the adapters with ``peft``."""
    total_params: int = 0

    def __str__(self) -> str:
        best = "no checkpoint"
        if self.best_step is not None:
            best = f"best step {self.best_step} (validation loss {self.best_val_loss:.4f})"
        return (f"{self.stop_reason} at step {self.final_step} after {self.wall_s / 60:.1f} min; {best}; "
                f"{self.trainable_params:,} of {self.total_params:,} parameters trained; "
                f"kept: {self.best_checkpoint}" + (f"\n{self.message}" if self.message else ""))


# ── Data ────────────────────────────────────────────────────────────────────────────────────


def load_or_make_split(dataset: LeRobotDataset, config: TrainConfig) -> Split:
    """The dataset's saved episode split, or a new one saved next to it so every run shares it."""
    from course_lib.datasets import load_split, save_split, split_episodes, split_path

    path = split_path(dataset)
    if path.is_file():
        return load_split(path)
    split = split_episodes(dataset, val_fraction=config.val_fraction, seed=config.seed)
    save_split(split, path)
    return split


def check_split(split: Split, dataset: LeRobotDataset, config: TrainConfig) -> None:
    """Refuse a split of other episodes, or a validation set too small for a meaningful loss."""
    from course_lib.datasets import split_path

    if sorted(split.train + split.val) != list(range(dataset.num_episodes)):
        raise ValueError(
            f"The split in {split_path(dataset)} covers {len(split.train) + len(split.val)} episodes, but the "
            f"dataset has {dataset.num_episodes} (episodes were added or removed since it was made). Delete "
            "that file to split the dataset again; runs trained on the old split are not comparable."
        )
    if not split.val:
        raise ValueError(
            f"The validation split in {split_path(dataset)} has no episodes, so overfitting cannot be "
            "detected. Delete that file to make a new split, or record more episodes (10+ per task)."
        )
    lengths = dataset.meta.episodes["length"]
    val_frames = sum(int(lengths[episode]) for episode in split.val)
    if val_frames < config.min_val_frames:
        raise ValueError(
            f"The validation split has only {val_frames} frames (< min_val_frames={config.min_val_frames}). "
            "Record more or longer episodes, or raise val_fraction and delete "
            f"{split_path(dataset)} to split again."
        )


def select_input_features(policy_config, dataset: LeRobotDataset, wanted: tuple[str, ...] | None) -> None:
    """Give the policy exactly the requested observation features, or say which ones are missing."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    if wanted is None:
        return  # make_policy takes every observation feature of the dataset
    available = dataset_to_policy_features(dataset.meta.features)
    missing = [name for name in wanted if name not in available]
    if missing:
        observed = sorted(name for name in available if name.startswith("observation."))
        raise ValueError(
            f"The policy wants {missing}, which the dataset at {dataset.root} does not have. "
            f"It has {observed}. Choose features from that list, or record the dataset with that "
            "camera/feature."
        )
    policy_config.input_features = {name: available[name] for name in wanted}


def check_base_matches_dataset(policy_config, dataset: LeRobotDataset) -> None:
    """A pretrained policy finds its inputs, its normalisation statistics and its actions by feature name:
    refuse a dataset whose names or shapes differ, instead of training on features it cannot match."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    available = dataset_to_policy_features(dataset.meta.features)
    problems = []
    for name, feature in {**policy_config.input_features, **policy_config.output_features}.items():
        if name not in available:
            problems.append(f"{name} is not in the dataset")
        elif feature.type.value != "VISUAL" and tuple(feature.shape) != tuple(available[name].shape):
            problems.append(f"{name} has shape {tuple(available[name].shape)} in the dataset, {tuple(feature.shape)} "
                            "in the base")
    if problems:
        names = sorted(name for name in available if name.startswith(("observation.", "action")))
        where = f" at {policy_config.pretrained_path}" if policy_config.pretrained_path else ""
        raise ValueError(
            f"The pretrained policy{where} does not match the dataset at {dataset.root}: "
            f"{'; '.join(problems)}. The dataset has {names}. Rename the dataset's features to the base's "
            """(lerobot-train: --rename_map='{"observation.images.front": "observation.images.camera1"}'), or """
            "fine-tune a base trained on the same robot and cameras.")


def check_inputs_vary(policy_config, dataset: LeRobotDataset) -> None:
    """Refuse a normalised input that never changes in the dataset.

    Normalising divides by the dataset's standard deviation; for a constant value that is ~0, so
    training sees exactly 0 while the slightest change at test time (a bumped cube, sensor noise)
    arrives as an input of a million. The policy then behaves arbitrarily.
    """
    from lerobot.configs import FeatureType, NormalizationMode
    from lerobot.utils.feature_utils import dataset_to_policy_features

    mapping = policy_config.normalization_mapping
    inputs = policy_config.input_features or {  # None selected: make_policy will take them all
        name: feature for name, feature in dataset_to_policy_features(dataset.meta.features).items()
        if feature.type is not FeatureType.ACTION}
    for name, feature in inputs.items():
        if feature.type is FeatureType.VISUAL or mapping.get(feature.type.value) is NormalizationMode.IDENTITY:
            continue
        std = np.asarray(dataset.meta.stats[name]["std"], dtype=float)
        constant = np.flatnonzero(std < 1e-6).tolist()
        if constant:
            names = dataset.meta.features[name].get("names") or []
            labels = [names[i] if i < len(names) else str(i) for i in constant]
            raise ValueError(
                f"{name} has values that never change in {dataset.root}: {labels}. Normalised, they "
                "would turn any change at test time into a huge input. Leave that feature out, or record "
                "demonstrations in which these values vary."
            )


def unread_videos(policy_config, dataset: LeRobotDataset) -> list[str]:
    """Camera videos of the dataset that the policy does not read (none when it reads everything)."""
    if not policy_config.input_features:  # no selection: make_policy takes every feature
        return []
    return [key for key in dataset.meta.video_keys if key not in policy_config.input_features]


def episode_dataset(config: TrainConfig, episodes: list[int], delta_timestamps: dict,
                    skip_videos: list[str] = (), image_transforms: Callable | None = None) -> LeRobotDataset:
    """The frames of ``episodes``, without decoding the videos in ``skip_videos``.

    LeRobotDataset 0.6.1 decodes every video its metadata lists for each sample, read or not:
    for a state-only policy two camera videos, ≈ 19 ms per sample against ≈ 0.24 ms for the rest
    of the row. This dataset's own copy of the metadata therefore lists only the videos the policy
    reads (the files, the full dataset's metadata and its statistics are untouched).
    """
    from lerobot.datasets import LeRobotDataset

    dataset = LeRobotDataset(
        config.repo_id or f"local/{Path(config.dataset_root).name}", root=config.dataset_root,
        episodes=episodes, return_uint8=True, image_transforms=image_transforms,
        delta_timestamps={key: value for key, value in (delta_timestamps or {}).items() if key not in skip_videos}
        or None,
    )
    info = dataset.meta.info
    info.features = {key: value for key, value in info.features.items() if key not in skip_videos}
    return dataset


def training_transforms(lerobot_config) -> Callable | None:
    """LeRobot's image augmentation for the training frames, as its dataset factory builds it (``None`` if off)."""
    from lerobot.transforms import ImageTransforms

    transforms = lerobot_config.dataset.image_transforms
    return ImageTransforms(transforms) if transforms.enable else None


def spread_subset(dataset: LeRobotDataset, max_frames: int) -> torch.utils.data.Dataset:
    """At most ``max_frames`` frames evenly spaced over the dataset: every held-out episode counts."""
    import torch

    if len(dataset) <= max_frames:
        return dataset
    indices = np.linspace(0, len(dataset) - 1, max_frames).round().astype(int).tolist()
    return torch.utils.data.Subset(dataset, indices)


def images_to_float(batch: dict, camera_keys: list[str]) -> dict:
    """uint8 frames (cheap to load) → float in [0, 1], what the policies' normalisers expect."""
    import torch

    for key in camera_keys:
        if key in batch and batch[key].dtype == torch.uint8:
            batch[key] = batch[key].to(torch.float32) / 255.0
    return batch


def endless(loader: torch.utils.data.DataLoader) -> Iterator[dict]:
    while True:
        yield from loader


# ── Building the LeRobot pieces ─────────────────────────────────────────────────────────────


def policy_config_for(config: TrainConfig, device: str):
    """LeRobot's ``ACTConfig`` / ``DiffusionConfig`` without downloads and without hub pushes.

    Their presets normalise images, joint state and actions but leave ``environment_state`` raw.
    Cube positions in metres vary by a few centimetres, and Adam changes each weight by about the
    learning rate per step, so the policy needs tens of thousands of steps to grow weights large
    enough to notice them: it learns to ignore the cube (measured: 4 successes in 100). Normalising
    that feature like the joint state fixes it.

    ACT's preset also trains its ResNet at a tenth of the learning rate (``optimizer_lr_backbone``),
    which suits fine-tuning ImageNet weights; a backbone that starts from random weights must learn
    most, so here it gets the same learning rate as the rest of the model.
    """
    from lerobot.configs import FeatureType
    from lerobot.policies import make_policy_config

    check_policy_options(config.policy, config.policy_options)
    check_peft_options(config.peft)
    options = {name: tuple(value) if isinstance(value, list) else value
               for name, value in config.policy_options.items()}
    if config.policy == "act":
        options.setdefault("optimizer_lr_backbone", config.lr)
    if config.pretrained_path is not None:
        policy_config = pretrained_policy_config(config, device, options)
    else:
        if config.policy in ("act", "diffusion"):
            options["pretrained_backbone_weights"] = None
        policy_config = make_policy_config(config.policy, device=device, push_to_hub=False, **options)
    if config.policy == "smolvla":
        from course_lib.smolvla.backbone import check_backbone

        if not str(policy_config.vlm_model_name).startswith("HuggingFaceTB/"):
            check_backbone(policy_config.vlm_model_name)
    mapping = policy_config.normalization_mapping
    mapping.setdefault(FeatureType.ENV.value, mapping[FeatureType.STATE.value])
    return policy_config


def saved_policy_config(checkpoint: str | Path):
    """The policy config saved in a checkpoint folder (``config.json``), of whatever type it is.

    LeRobot finds the config class by the ``type`` in the file, among the classes that importing
    ``lerobot.policies`` registers; without that import the registry is empty and every type is "not registered".
    """
    from lerobot.configs.policies import PreTrainedConfig

    importlib.import_module("lerobot.policies")  # registers ACTConfig, SmolVLAConfig, ... by type name

    return PreTrainedConfig.from_pretrained(checkpoint)


def pretrained_policy_config(config: TrainConfig, device: str, options: dict[str, Any]):
    """The saved config of ``config.pretrained_path`` with ``options`` on top, as ``--policy.path`` builds it."""
    policy_config = saved_policy_config(config.pretrained_path)
    if policy_config.type != config.policy:
        raise ValueError(f"{config.pretrained_path} holds a {policy_config.type} policy, not {config.policy}: "
                         f"set policy={policy_config.type!r}, or point pretrained_path at a {config.policy} checkpoint.")
    for name, value in options.items():
        setattr(policy_config, name, value)
    policy_config.device, policy_config.push_to_hub = device, False
    policy_config.pretrained_path = Path(config.pretrained_path)
    return policy_config


def check_policy_options(policy: str, options: dict[str, Any]) -> None:
    """Refuse a ``policy_options`` key that LeRobot's policy config does not have, naming close matches.

    Without this a typo reaches the config's constructor and ends in a bare ``TypeError``.
    """
    from lerobot.configs.policies import PreTrainedConfig

    config_class = PreTrainedConfig.get_choice_class(policy)
    refuse_unknown_fields(config_class, options, f"{policy} policy option")


def check_peft_options(options: dict[str, Any] | None) -> None:
    """Refuse a ``peft`` key that LeRobot's ``PeftConfig`` (the ``--peft.*`` flags) does not have."""
    from lerobot.configs.default import PeftConfig

    refuse_unknown_fields(PeftConfig, options or {}, "peft option")


def refuse_unknown_fields(config_class: type, options: dict[str, Any], what: str) -> None:
    """A ``ValueError`` naming each key of ``options`` that is not a field of ``config_class``, and close matches."""
    import difflib

    known = sorted(item.name for item in fields(config_class) if item.init)
    problems = []
    for name in options:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=3)
            problems.append(f"{name!r}" + (f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""))
    if problems:
        raise ValueError(
            f"Unknown {what} {', '.join(problems)}. The options are the fields of LeRobot's "
            f"{config_class.__name__}: {', '.join(known)}."
        )


def pipeline_config(config: TrainConfig, policy_config, train_episodes: list[int]):
    """The ``lerobot-train`` config equivalent to ours: saved with every checkpoint, so the
    checkpoint is a normal LeRobot checkpoint (``lerobot-eval --policy.path=...`` loads it)."""
    from lerobot.configs.default import DatasetConfig, PeftConfig, WandBConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.optim.optimizers import AdamWConfig
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
    from lerobot.transforms import ImageTransformsConfig

    return TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=config.repo_id or f"local/{Path(config.dataset_root).name}",
                              root=str(config.dataset_root), episodes=train_episodes,
                              image_transforms=ImageTransformsConfig(enable=config.image_transforms)),
        policy=policy_config,
        output_dir=Path(config.output_dir),
        steps=config.steps,
        batch_size=config.batch_size,
        num_workers=config.num_workers,
        seed=config.seed,
        eval_steps=config.eval_every,
        save_freq=config.eval_every,
        use_policy_training_preset=False,
        optimizer=AdamWConfig(lr=config.lr, weight_decay=config.weight_decay,
                              grad_clip_norm=config.grad_clip_norm),
        scheduler=CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=config.warmup_steps, num_decay_steps=config.steps,
            peak_lr=config.lr, decay_lr=config.lr * config.final_lr_fraction),
        wandb=WandBConfig(enable=config.wandb, project="so100-course"),
        peft=None if config.peft is None else PeftConfig(**config.peft),
    )


def make_accelerator(config: TrainConfig):
    """Accelerate picks the device (and DDP under ``accelerate launch``); ``device="cpu"`` forces CPU."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    return Accelerator(
        cpu=config.device == "cpu",
        mixed_precision=config.mixed_precision,
        step_scheduler_with_optimizer=False,  # LeRobot's scheduler counts optimizer steps itself
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
    )


# ── Resume ──────────────────────────────────────────────────────────────────────────────────


def checkpoints_dir(output_dir: Path) -> Path:
    from lerobot.utils.constants import CHECKPOINTS_DIR

    return Path(output_dir) / CHECKPOINTS_DIR


def comparable(saved_config: dict) -> dict:
    """A saved config with the dataset named by its folder, not by the absolute path it had.

    A teacher prepares a workspace and copies it to each learner's machine, at another path; the
    dataset is still the same one (``check_split`` refuses one whose episodes changed).
    """
    return {**saved_config, "dataset_root": Path(saved_config["dataset_root"]).name}


def learning_settings(values: dict) -> dict:
    """The fields that decide what a run learns: a field that an older course version did not save takes
    its default, and the fields (``RESUME_MAY_CHANGE``) and ``policy_options`` (``INFERENCE_OPTIONS``)
    that a resumed run may change are left out."""
    defaults = TrainConfig(dataset_root=Path(), output_dir=Path()).to_json()
    values = {name: value for name, value in comparable({**defaults, **values}).items()
              if name not in RESUME_MAY_CHANGE}
    options = {key: value for key, value in values["policy_options"].items() if key not in INFERENCE_OPTIONS}
    return {**values, "policy_options": options}


def check_same_config(config: TrainConfig, output_dir: Path) -> None:
    """Resuming is only honest with the config that wrote the checkpoints."""
    saved = learning_settings(json.loads((Path(output_dir) / COURSE_CONFIG_FILE).read_text()))
    current = learning_settings(config.to_json())
    differing = [name for name in current if saved.get(name) != current[name]]
    if differing:
        details = "; ".join(f"{name}: saved {saved.get(name)!r}, now {current[name]!r}" for name in differing)
        raise ValueError(
            f"{output_dir} holds a run with a different config ({details}). Use the same settings to "
            "resume, or choose a new --output-dir for a new run."
        )


def wrap_with_peft(policy, peft_config):
    """LeRobot's ``wrap_with_peft``, without its SmolVLA warning "Training SmolVLA from scratch using PEFT".

    LeRobot warns whenever ``load_vlm_weights`` is false, which is also the case for a base whose VLM
    was trained by the course: its weights came from ``pretrained_path``, not from the backbone folder.
    ``TrainConfig`` already refuses PEFT without a ``pretrained_path``, the case the warning is for.
    """
    logging.disable(logging.WARNING)
    try:
        return policy.wrap_with_peft(peft_cli_overrides=asdict(peft_config))
    finally:
        logging.disable(logging.NOTSET)


def load_weights(policy, folder: Path) -> None:
    """Put a checkpoint's weights into ``policy``: the whole model, or only its adapters (PEFT)."""
    from safetensors.torch import load_file, load_model

    if (folder / "adapter_model.safetensors").exists():
        from peft import set_peft_model_state_dict

        set_peft_model_state_dict(policy, load_file(folder / "adapter_model.safetensors"))
    else:
        load_model(policy, str(folder / "model.safetensors"))


def save_progress(checkpoint_dir: Path, stopper: EarlyStopping, train_losses: list) -> None:
    from lerobot.utils.constants import TRAINING_STATE_DIR

    state = {**asdict(stopper), "train_losses": train_losses}
    (checkpoint_dir / TRAINING_STATE_DIR / PROGRESS_FILE).write_text(json.dumps(state))


def load_progress(checkpoint_dir: Path) -> tuple[EarlyStopping, list[tuple[int, float]]]:
    from lerobot.utils.constants import TRAINING_STATE_DIR

    state = json.loads((checkpoint_dir / TRAINING_STATE_DIR / PROGRESS_FILE).read_text())
    train_losses = [tuple(pair) for pair in state.pop("train_losses")]
    stopper = EarlyStopping(**state)
    stopper.history = [tuple(pair) for pair in stopper.history]
    return stopper, train_losses


def link(checkpoint_dir: Path, name: str) -> None:
    """Point ``checkpoints/<name>`` at a step folder with a relative symlink, like LeRobot's ``last``.

    The new link is made beside the old one and renamed over it, so a kill at any moment leaves
    either the old link or the new one, never none (LeRobot's ``update_last_checkpoint`` deletes
    first, and a run killed in between would start again from step 0).
    """
    staged = checkpoint_dir.parent / f".{name}.new"
    if staged.is_symlink():
        staged.unlink()
    staged.symlink_to(checkpoint_dir.name)
    staged.replace(checkpoint_dir.parent / name)


def prune_checkpoints(folder: Path) -> None:
    """Keep only the ``best`` and ``last`` step folders: checkpoints with optimizer state are large."""
    from lerobot.utils.constants import LAST_CHECKPOINT_LINK

    keep = {(folder / name).resolve() for name in (BEST_CHECKPOINT_LINK, LAST_CHECKPOINT_LINK)
            if (folder / name).exists()}
    for step_dir in folder.iterdir():
        if not step_dir.is_symlink() and step_dir.resolve() not in keep:
            shutil.rmtree(step_dir)


# ── Training ────────────────────────────────────────────────────────────────────────────────


def validation_loss(policy, loader, preprocessor, camera_keys: list[str], accelerator) -> float:
    """Mean loss on held-out episodes, computed the way ``lerobot-train`` does (eval mode, no grad)."""
    import torch

    policy.eval()
    losses = []
    # Diffusion and flow-matching losses draw noise and times: the same draws at every evaluation, so
    # that early stopping compares models, not dice. fork_rng leaves the training's random stream as it was.
    with torch.random.fork_rng(), torch.no_grad(), accelerator.autocast():
        torch.manual_seed(0)
        for batch in loader:
            loss, _ = policy.forward(preprocessor(images_to_float(batch, camera_keys)))
            losses.append(loss.item())
    policy.train()
    mean = torch.tensor(float(np.mean(losses)), device=accelerator.device)
    return accelerator.reduce(mean, reduction="mean").item()


def _tracker(config: TrainConfig, dataset: LeRobotDataset, step: int, accelerator) -> MetricsTracker:
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    meters = {
        "loss": AverageMeter("loss", ":.3f", reduction="mean"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f", reduction="max"),
        "dataloading_s": AverageMeter("data_s", ":.3f", reduction="max"),
    }
    return MetricsTracker(config.batch_size, dataset.num_frames, dataset.num_episodes, meters,
                          initial_step=step, accelerator=accelerator)


def gradient_spike(grad_norm: float, recent: deque[float]) -> float | None:
    """The recent median when ``grad_norm`` is a spike above it (see ``GRAD_SPIKE_FACTOR``), else None.

    Needs a fifth of the window as history: the first steps' norms fall fast and are no baseline.
    """
    if len(recent) < recent.maxlen // 5:
        return None
    median = statistics.median(recent)
    return median if 0 < median and grad_norm > GRAD_SPIKE_FACTOR * median else None


class Run:
    """The state of one training run: the LeRobot objects plus our bookkeeping.

    :func:`train` and :func:`sanity_run` drive it; it is a class only so that the pieces built once
    (policy, loaders, logger) are not passed around a dozen functions.
    """

    def __init__(self, config: TrainConfig):
        import torch
        from lerobot.common.train_utils import load_training_state
        from lerobot.datasets import EpisodeAwareSampler, compute_sampler_state
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.optim.factory import make_optimizer_and_scheduler
        from lerobot.policies import make_policy, make_pre_post_processors
        from lerobot.utils.constants import LAST_CHECKPOINT_LINK, PRETRAINED_MODEL_DIR
        from lerobot.utils.random_utils import set_seed
        from course_lib.datasets import load_local_dataset

        self.config = config
        if config.threads:
            torch.set_num_threads(config.threads)
        self.accelerator = make_accelerator(config)
        set_seed(config.seed, accelerator=self.accelerator)
        self.is_main = self.accelerator.is_main_process
        self.ckpt_dir = checkpoints_dir(config.output_dir)
        self.resuming = (self.ckpt_dir / LAST_CHECKPOINT_LINK).exists()
        if self.resuming:
            check_same_config(config, config.output_dir)

        self.policy_config = policy_config_for(config, self.accelerator.device.type)
        full = load_local_dataset(Path(config.dataset_root), config.repo_id)
        self.split = load_or_make_split(full, config)
        check_split(self.split, full, config)
        if config.pretrained_path is not None:
            check_base_matches_dataset(self.policy_config, full)
        select_input_features(self.policy_config, full, config.features)
        check_inputs_vary(self.policy_config, full)
        self.camera_keys = full.meta.camera_keys
        self.lerobot_config = pipeline_config(config, self.policy_config, self.split.train)

        delta_timestamps = resolve_delta_timestamps(self.policy_config, full.meta)
        skip = unread_videos(self.policy_config, full)
        self.train_set = episode_dataset(config, self.split.train, delta_timestamps, skip,
                                         training_transforms(self.lerobot_config))
        val_set = spread_subset(episode_dataset(config, self.split.val, delta_timestamps, skip), config.max_val_frames)
        self.policy = make_policy(self.policy_config, ds_meta=full.meta)
        if config.peft is not None:  # as lerobot-train does with --peft.*
            self.policy = wrap_with_peft(self.policy, self.lerobot_config.peft)
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            self.policy_config, dataset_stats=full.meta.stats)
        self.optimizer, self.scheduler = make_optimizer_and_scheduler(self.lerobot_config, self.policy)
        self.trainable_params = sum(p.numel() for p in self.policy.parameters() if p.requires_grad)
        self.total_params = sum(p.numel() for p in self.policy.parameters())

        self.step = 0
        self.recent_grad_norms: deque[float] = deque(maxlen=GRAD_NORM_WINDOW)
        self.quiet_until = 0  # at most one gradient-spike warning per evaluation window
        self.stopper = EarlyStopping(patience=config.patience)
        self.train_losses: list[tuple[int, float]] = []
        if self.resuming:
            last = (self.ckpt_dir / LAST_CHECKPOINT_LINK).resolve()
            self.step, self.optimizer, self.scheduler = load_training_state(last, self.optimizer, self.scheduler)
            load_weights(self.policy, last / PRETRAINED_MODEL_DIR)
            self.stopper, self.train_losses = load_progress(last)

        sampler = EpisodeAwareSampler(
            self.train_set.meta.episodes["dataset_from_index"], self.train_set.meta.episodes["dataset_to_index"],
            episode_indices_to_use=self.train_set.episodes,
            drop_n_last_frames=getattr(self.policy_config, "drop_n_last_frames", 0),
            shuffle=True, seed=config.seed, absolute_to_relative_idx=self.train_set.absolute_to_relative_idx,
        )
        if self.step:
            sampler.load_state_dict(compute_sampler_state(
                self.step, len(sampler), config.batch_size, self.accelerator.num_processes))
        pin = self.accelerator.device.type == "cuda"
        train_loader = torch.utils.data.DataLoader(
            self.train_set, batch_size=config.batch_size, sampler=sampler, num_workers=config.num_workers,
            pin_memory=pin)
        val_loader = torch.utils.data.DataLoader(
            val_set, batch_size=config.batch_size, shuffle=False, num_workers=config.num_workers, pin_memory=pin)
        self.policy, self.optimizer, train_loader, self.scheduler, self.val_loader = self.accelerator.prepare(
            self.policy, self.optimizer, train_loader, self.scheduler, val_loader)
        self.batches = endless(train_loader)
        self.tracker = _tracker(config, self.train_set, self.step, self.accelerator)
        self.writer = self._make_writer()
        self.wandb = self._make_wandb()

    def _make_writer(self):
        if not self.is_main:
            return None
        from torch.utils.tensorboard import SummaryWriter

        Path(self.config.output_dir).mkdir(parents=True, exist_ok=True)
        (Path(self.config.output_dir) / COURSE_CONFIG_FILE).write_text(json.dumps(self.config.to_json(), indent=2))
        return SummaryWriter(str(Path(self.config.output_dir) / "tensorboard"), purge_step=self.step or None)

    def _make_wandb(self):
        if not (self.config.wandb and self.is_main):
            return None
        from lerobot.common.wandb_utils import WandBLogger

        return WandBLogger(self.lerobot_config)

    def log(self, values: dict[str, float], mode: str = "train") -> None:
        if self.writer is not None:
            for name, value in values.items():
                self.writer.add_scalar(f"{mode}/{name}", value, self.step)
        if self.wandb is not None:
            self.wandb.log_dict(values, self.step, mode=mode)

    def train_step(self) -> tuple[float, float, float, float]:
        """One LeRobot ``update_policy`` step.

        Returns (loss, action loss, grad norm, seconds waiting for data). The *action loss* is what
        the validation loss measures: for ACT the training loss also holds the VAE's KL term
        (× ``kl_weight``), which inference does not use, so only ``l1_loss`` compares with validation.
        """
        from lerobot.scripts.lerobot_train import update_policy  # looked up per call: tests replace it

        start = time.perf_counter()
        batch = self.preprocessor(images_to_float(next(self.batches), self.camera_keys))
        data_s = time.perf_counter() - start
        self.tracker, outputs = update_policy(self.tracker, self.policy, batch, self.optimizer,
                                              self.config.grad_clip_norm, accelerator=self.accelerator,
                                              lr_scheduler=self.scheduler)
        self.tracker.step()
        self.step += 1
        loss, grad_norm = self.tracker.loss.val, self.tracker.grad_norm.val
        action_loss = float((outputs or {}).get("l1_loss", loss))
        self.log({"loss": loss, "action_loss": action_loss, "grad_norm": grad_norm, "lr": self.tracker.lr.val})
        self.warn_on_gradient_spike(grad_norm)
        return loss, action_loss, grad_norm, data_s

    def warn_on_gradient_spike(self, grad_norm: float) -> None:
        """Warn (at most once per evaluation window) when the gradient norm jumps far above its recent level."""
        median = gradient_spike(grad_norm, self.recent_grad_norms)
        self.recent_grad_norms.append(grad_norm)
        if median is not None and self.is_main and self.step >= self.quiet_until:
            log.warning("step %d: gradient norm %.1f is %.0f× the recent median %.1f (clipped to %g). A single "
                        "spike is harmless; if the loss jumps or keeps rising afterwards, lower the lr (now %g).",
                        self.step, grad_norm, grad_norm / median, median, self.config.grad_clip_norm,
                        self.config.lr)
            self.quiet_until = self.step + self.config.eval_every

    def evaluate_and_checkpoint(self) -> None:
        """Validation loss, then a LeRobot checkpoint; ``best`` follows the lowest validation loss."""
        val_loss = validation_loss(self.policy, self.val_loader, self.preprocessor, self.camera_keys,
                                   self.accelerator)
        improved = self.stopper.update(self.step, val_loss)
        self.log({"loss": val_loss}, mode="val")
        self.checkpoint(is_best=improved)

    def checkpoint(self, is_best: bool = False) -> None:
        """Write ``checkpoints/<step>`` in LeRobot's layout plus our early-stopping state; link ``last``."""
        from lerobot.common.train_utils import get_step_checkpoint_dir, save_checkpoint
        from lerobot.utils.constants import LAST_CHECKPOINT_LINK

        if self.is_main:
            folder = get_step_checkpoint_dir(Path(self.config.output_dir), self.config.steps, self.step)
            save_checkpoint(folder, self.step, self.lerobot_config, self.accelerator.unwrap_model(self.policy),
                            self.optimizer, self.scheduler, self.preprocessor, self.postprocessor,
                            num_processes=self.accelerator.num_processes, batch_size=self.config.batch_size)
            save_progress(folder, self.stopper, self.train_losses)
            link(folder, LAST_CHECKPOINT_LINK)
            if is_best:
                link(folder, BEST_CHECKPOINT_LINK)
            prune_checkpoints(self.ckpt_dir)
        self.accelerator.wait_for_everyone()

    def result(self, stop_reason: str, wall_s: float, message: str = "") -> TrainResult:
        best = self.ckpt_dir / BEST_CHECKPOINT_LINK
        return TrainResult(
            output_dir=Path(self.config.output_dir), best_checkpoint=best if best.exists() else None,
            best_step=self.stopper.best_step, best_val_loss=self.stopper.best_loss, final_step=self.step,
            stop_reason=stop_reason, train_losses=list(self.train_losses), val_losses=list(self.stopper.history),
            wall_s=wall_s, message=message, trainable_params=self.trainable_params, total_params=self.total_params,
        )

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.accelerator.end_training()


def nan_message(step: int, config: TrainConfig) -> str:
    return (f"The loss became NaN/inf at step {step}; training stopped and the last good checkpoint "
            f"was kept. Lower the learning rate (now {config.lr:g}) or check the dataset for NaNs "
            "(course_lib.datasets.validate_episodes).")


def stopped_early(stopper: EarlyStopping, step: int, config: TrainConfig) -> bool:
    """Patience ran out *before* the last step; at the last step the run simply finished."""
    return stopper.should_stop and step < config.steps


def early_stop_message(stopper: EarlyStopping, config: TrainConfig) -> str:
    return f"No better validation loss for {config.patience} evaluations; best at step {stopper.best_step}."


def train(config: TrainConfig, on_step: Callable[[int, float], None] | None = None) -> TrainResult:
    """Train, validate every ``eval_every`` steps, stop early, and return where the best model is.

    Calling it again with the same config after an interruption resumes from ``checkpoints/last``.
    ``on_step(step, loss)`` is called after each optimizer step, before any evaluation (the
    benchmark times steps with it).
    """
    from tqdm.auto import tqdm

    run = Run(config)
    start, stop_reason, message = time.perf_counter(), "finished", ""
    if stopped_early(run.stopper, run.step, config):  # a rerun of a run that already stopped
        run.close()
        return run.result("early_stopping", 0.0, early_stop_message(run.stopper, config))
    budget = config.steps if config.max_steps_this_run is None else min(config.steps, run.step + config.max_steps_this_run)
    progress = tqdm(total=config.steps, initial=run.step, desc="train", disable=not run.is_main)
    while run.step < budget:
        loss, action_loss, _, _ = run.train_step()
        if not math.isfinite(loss):
            stop_reason, message = "nan_loss", nan_message(run.step, config)
            log.error(message)
            break
        run.train_losses.append((run.step, action_loss))
        progress.update(1)
        progress.set_postfix(loss=f"{loss:.3f}", best_val=f"{run.stopper.best_loss:.3f}")
        if on_step is not None:
            on_step(run.step, loss)
        if run.step % config.eval_every == 0 or run.step == config.steps:
            run.evaluate_and_checkpoint()
            if stopped_early(run.stopper, run.step, config):
                stop_reason, message = "early_stopping", early_stop_message(run.stopper, config)
                break
    else:
        if run.step < config.steps:
            stop_reason = "paused"
            if run.step % config.eval_every:  # not already saved by the evaluation
                run.checkpoint()
    progress.close()
    run.close()
    return run.result(stop_reason, time.perf_counter() - start, message)


# ── Sanity check before a long run ──────────────────────────────────────────────────────────


@dataclass
class SanityReport:
    """Three questions worth answering in minutes before spending an hour."""

    first_loss: float
    last_loss: float
    loss_falls: bool
    gradients_finite: bool
    data_wait_fraction: float
    """Share of step time spent waiting for data; above ~0.3 the loader is the bottleneck."""
    steps_per_s: float

    @property
    def ok(self) -> bool:
        return self.loss_falls and self.gradients_finite and self.data_wait_fraction < 0.3


def sanity_run(config: TrainConfig, steps: int = 200) -> SanityReport:
    """Train ``steps`` steps in a scratch folder: does the loss fall, are gradients finite, is data fast?

    Nothing is written to ``config.output_dir``: the run goes to ``<output_dir>.sanity`` and is deleted.
    """
    scratch = Path(str(config.output_dir) + ".sanity")
    shutil.rmtree(scratch, ignore_errors=True)
    run = Run(replace(config, output_dir=scratch, steps=max(steps, 1), warmup_steps=min(config.warmup_steps, steps // 10)))
    losses, finite, data_s, start = [], True, 0.0, time.perf_counter()
    try:
        for _ in range(steps):
            loss, _, grad_norm, waited = run.train_step()
            losses.append(loss)
            finite &= math.isfinite(grad_norm) and math.isfinite(loss)
            data_s += waited
    finally:
        run.close()
        shutil.rmtree(scratch, ignore_errors=True)
    total = time.perf_counter() - start
    window = max(1, len(losses) // 10)
    first, last = float(np.mean(losses[:window])), float(np.mean(losses[-window:]))
    return SanityReport(first_loss=first, last_loss=last, loss_falls=last < first, gradients_finite=finite,
                        data_wait_fraction=data_s / total, steps_per_s=steps / total)


# ── Plot ────────────────────────────────────────────────────────────────────────────────────


def plot_losses(result: TrainResult):
    """Train and validation loss against steps, with the best (kept) step and the stop marked."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(7, 4))
    if result.train_losses:
        steps, losses = zip(*result.train_losses)
        axes.plot(steps, losses, alpha=0.5, label="train (action) loss")
    if result.val_losses:
        steps, losses = zip(*result.val_losses)
        axes.plot(steps, losses, "o-", label="validation loss")
    if result.best_step is not None:
        axes.axvline(result.best_step, color="green", linestyle="--",
                     label=f"best (kept) step {result.best_step}")
    if result.stop_reason == "early_stopping":
        axes.axvline(result.final_step, color="red", linestyle=":", label=f"early stop at {result.final_step}")
    axes.set(xlabel="step", ylabel="loss", yscale="log", title=f"Training ({result.stop_reason})")
    axes.legend()
    figure.tight_layout()
    return figure


# ── Command line ────────────────────────────────────────────────────────────────────────────


def json_object(text: str) -> dict[str, Any]:
    """An argparse ``type`` for ``--policy-options``: a JSON object, or a message saying how to write one."""
    import argparse

    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not valid JSON ({error.msg}); write an object with double quotes, "
            """e.g. '{"dim_model": 64}'""") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object; write e.g. '{{\"dim_model\": 64}}'")
    return value


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    parser = cli.parser("Train an ACT or Diffusion policy on a local dataset.", prog="python -m course_lib.train")
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--policy", choices=["act", "diffusion"], default="act")
    parser.add_argument("--scale", choices=list(SCALES), default="workshop")
    parser.add_argument("--repo-id")
    parser.add_argument("--features", nargs="+", help="observation features to use (default: all)")
    parser.add_argument("--policy-options", type=json_object, default={},
                        help='JSON overrides of the policy config, e.g. \'{"dim_model": 64}\'')
    positive, counts = cli.at_least(1), cli.at_least(0)
    for name, kind in (("steps", positive), ("batch-size", positive), ("lr", float), ("warmup-steps", counts),
                       ("grad-clip-norm", float), ("eval-every", positive), ("patience", positive), ("seed", int),
                       ("num-workers", counts), ("threads", positive), ("max-steps-this-run", positive),
                       ("device", str), ("mixed-precision", str)):
        parser.add_argument(f"--{name}", type=kind)
    parser.add_argument("--wandb", action="store_true", help="also log to Weights & Biases")
    parser.add_argument("--image-transforms", action="store_true",
                        help="augment the training frames with LeRobot's image transforms")
    args = vars(parser.parse_args(argv))
    del args["traceback"]  # cli.run handles it
    fixed = {name: args.pop(name) for name in ("scale", "policy", "dataset_root", "output_dir")}
    overrides = {name: value for name, value in args.items() if value is not None}
    if overrides.get("features"):
        overrides["features"] = tuple(overrides["features"])
    return preset(fixed["scale"], fixed["policy"], fixed["dataset_root"], fixed["output_dir"], **overrides)


def _main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("course_lib").setLevel(logging.INFO)  # not the dependencies' INFO chatter (PyOpenGL…)
    result = train(parse_args(argv))
    print(f"stop_reason={result.stop_reason} final_step={result.final_step} best_step={result.best_step} "
          f"best_val_loss={result.best_val_loss:.4f} best_checkpoint={result.best_checkpoint} "
          f"wall_s={result.wall_s:.0f}")
    if result.message:
        print(result.message)
    return 1 if result.stop_reason == "nan_loss" else 0


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.train --dataset-root ... --output-dir ...``; errors print one line, exit 2."""
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
