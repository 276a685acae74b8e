"""Building the LeRobot pieces: the policy config, the ``lerobot-train`` pipeline config, Accelerate, PEFT.

Everything heavy is LeRobot's; this module translates a :class:`~course_lib.train.config.TrainConfig`
into LeRobot's configs and refuses options that LeRobot would silently ignore.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from course_lib.train.config import TrainConfig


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
        from course_lib.smolvla.backbone import check_backbone, resolve_backbone_paths

        resolve_backbone_paths(policy_config)  # a checkpoint saved in a checkout that has moved since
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
    from course_lib.smolvla.backbone import every_weight_from_the_checkpoint

    every_weight_from_the_checkpoint(policy_config)  # a SmolVLA base's own weights, not rounded to bfloat16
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
