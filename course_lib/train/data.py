"""The data a run trains and validates on: the saved episode split, the features, the frames.

Refuses early, with a message, what would otherwise fail an hour later or learn nothing: a split
that no longer matches the dataset, a feature the policy wants but the dataset lacks, an input
that never changes (normalised, it turns the smallest change at test time into a huge value).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from course_lib.train.config import TrainConfig

if TYPE_CHECKING:
    import torch
    from lerobot.datasets import LeRobotDataset
    from course_lib.datasets import Split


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
