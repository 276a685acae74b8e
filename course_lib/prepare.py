"""Turn a LeRobot dataset into what VLA fine-tuning scripts (OpenVLA-style) expect.

Three conversions: square 256×256 camera images, actions scaled to [−1, 1] with the dataset's
saved statistics, and one file with every episode, its task instruction and those statistics.

Why HDF5 and not RLDS: OpenVLA and Octo read RLDS, which is TensorFlow Datasets' episode
format, and every maintained writer of it (``tensorflow-datasets``, ``rlds``) needs TensorFlow, a
large install this CPU course otherwise never uses. HDF5 (``h5py``) holds the same episode records,
opens in any language, and is what many robot-learning codebases (robomimic, ACT) load. A learner
with TensorFlow installed would write RLDS with a ``tfds`` dataset builder reading these files.

File size: a 96×128 camera cropped and resized to 256×256 has 7× more pixels than it recorded, and
HDF5 compresses each frame on its own (gzip), where the dataset's video compresses across frames.
Measured on a two-episode smoke dataset (234 frames, 96×128): 256×256 frames took 46 MB raw, 12.4 MB
with gzip level 4, 12.0 MB with level 9 (2× the write time), 18.1 MB with lzf, and the same 12.4 MB
with chunks of 32 frames (gzip sees 32 KB at a time, less than one frame); lossless PNG frames
9–10 MB. Storing the 96×96 crop instead: 2.3 MB, 5.5× smaller, written about 3× faster; reading an
episode back takes about 3× longer (the resize). So the export never stores more
pixels than the camera recorded: images smaller than ``image_size`` are kept at their own square
size and :func:`load_hdf5_episode` resizes them to ``image_size`` when reading (bit for bit what
resizing before saving gives). Cameras at ``image_size`` or larger are stored at ``image_size``.

Image convention: the functions here work on torch ``(..., C, H, W)`` float tensors, the layout
torch models use. NumPy ``(..., H, W, C)`` uint8 images (what cameras, LeRobot videos and the HDF5
file hold) are accepted too and converted on the way in and back on the way out.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from lerobot.datasets import LeRobotDataset
from tqdm.auto import tqdm

from course_lib.datasets import (
    ACTION,
    STATE,
    Split,
    episode_frames,
    episode_tasks,
    normalization_stats,
)

VLA_IMAGE_SIZE = 256


# ── Images ──────────────────────────────────────────────────────────────────────────────────


def _crop_resize_chw(images: torch.Tensor, size: int) -> torch.Tensor:
    """Cut the largest centred square, then resize it (bilinear with antialiasing)."""
    height, width = images.shape[-2:]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    square = images[..., top : top + side, left : left + side]
    batch = square.reshape(-1, *square.shape[-3:])
    resized = F.interpolate(batch, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return resized.reshape(*square.shape[:-2], size, size)


def center_crop_resize(
    image: np.ndarray | torch.Tensor, size: int = VLA_IMAGE_SIZE
) -> np.ndarray | torch.Tensor:
    """Make images square without distorting them, then resize to ``size``×``size``.

    Squashing a 4:3 frame into a square would change the apparent shapes and distances the model
    learned from its pretraining images, so we crop the sides instead. Returns the input's kind:
    a uint8 ``(..., H, W, 3)`` array gives a uint8 array, a float ``(..., C, H, W)`` tensor a tensor.
    """
    if isinstance(image, torch.Tensor):
        return _crop_resize_chw(image.float(), size)
    chw = torch.from_numpy(np.ascontiguousarray(image)).movedim(-1, -3).float()
    resized = _crop_resize_chw(chw, size).round().clamp(0, 255).to(torch.uint8)
    return resized.movedim(-3, -1).numpy()


# ── Actions ─────────────────────────────────────────────────────────────────────────────────


def _action_bounds(stats: dict) -> tuple[np.ndarray, np.ndarray]:
    """q01 and q99 of the action, with a flat joint given a unit range so nothing divides by 0."""
    low, high = np.asarray(stats[ACTION]["q01"]), np.asarray(stats[ACTION]["q99"])
    return low, np.where(high > low, high, low + 1.0)


def normalize_actions(actions: np.ndarray, stats: dict, clip: bool = True) -> np.ndarray:
    """Map actions to [−1, 1] with the dataset's 1st and 99th percentiles (OpenVLA's BOUNDS_Q99).

    ``stats`` is the dictionary of :func:`course_lib.datasets.normalization_stats` (or its saved
    copy). The bounds come from the whole dataset and are saved with it, never from the current
    batch: with per-batch min/max the same joint angle would map to a different number (and so a
    different action token) in every batch, and at deployment, with no batch at all, the model's
    outputs could not be mapped back. Percentiles instead of min/max keep one outlier frame from
    squeezing all normal motion into a narrow band; values beyond them are clipped.
    """
    low, high = _action_bounds(stats)
    scaled = 2.0 * (np.asarray(actions, dtype=np.float64) - low) / (high - low) - 1.0
    return np.clip(scaled, -1.0, 1.0) if clip else scaled


def unnormalize_actions(normalized: np.ndarray, stats: dict) -> np.ndarray:
    """Inverse of :func:`normalize_actions`: model outputs in [−1, 1] back to joint targets."""
    low, high = _action_bounds(stats)
    return (np.asarray(normalized, dtype=np.float64) + 1.0) / 2.0 * (high - low) + low


# ── HDF5 export ─────────────────────────────────────────────────────────────────────────────


def episode_group_name(episode_index: int) -> str:
    return f"episode_{episode_index:06d}"


def _write_stats(file: h5py.File, stats: dict) -> None:
    for key, group in stats.items():
        for name, value in group.items():
            file.create_dataset(f"stats/{key}/{name}", data=value)


def _stored_side(images: np.ndarray, image_size: int) -> int:
    """The square side kept in the file: ``image_size``, or the camera's own if smaller (no upscaling)."""
    return min(image_size, *images.shape[-3:-1])


def _write_episode(
    file: h5py.File,
    dataset: LeRobotDataset,
    episode_index: int,
    image_size: int,
    cameras: tuple[str, ...],
    stats: dict,
) -> h5py.Group:
    frames = episode_frames(dataset, episode_index, cameras=cameras)
    group = file.create_group(episode_group_name(episode_index))
    group.attrs["task"] = episode_tasks(dataset)[episode_index]
    group.create_dataset("observation/state", data=frames["state"])
    for camera, images in frames.get("images", {}).items():
        side = _stored_side(images, image_size)
        group.create_dataset(
            f"observation/images/{camera}",
            data=center_crop_resize(images, side),
            chunks=(1, side, side, 3),
            compression="gzip",
        )
    group.create_dataset("action", data=frames["action"])
    group.create_dataset("action_normalized", data=normalize_actions(frames["action"], stats).astype(np.float32))
    return group


def _split_labels(split: Split) -> dict[int, str]:
    return {index: "train" for index in split.train} | {index: "val" for index in split.val}


def export_hdf5(
    dataset: LeRobotDataset,
    path: Path,
    split: Split | None = None,
    image_size: int = VLA_IMAGE_SIZE,
    cameras: tuple[str, ...] = ("front",),
) -> Path:
    """Write every episode to one HDF5 file, the form VLA fine-tuning loaders read.

    Layout: ``/episode_000000/{observation/state, observation/images/<camera>, action,
    action_normalized}`` with a ``task`` attribute (and ``split`` = ``"train"``/``"val"`` when a
    :class:`~course_lib.datasets.Split` is given), ``/stats/<feature>/<stat>`` with the statistics
    used for ``action_normalized``, and the fps, joint names, cameras and ``image_size`` as file
    attributes. Images are square, at most ``image_size`` on a side; smaller ones (a camera below
    ``image_size``) are resized on reading, see the module docstring for why.
    """
    stats = normalization_stats(dataset)
    split_of = _split_labels(split) if split else {}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as file:
        file.attrs["fps"] = dataset.fps
        file.attrs["joint_names"] = json.dumps(dataset.features[ACTION]["names"])
        file.attrs["cameras"] = json.dumps(list(cameras))
        file.attrs["image_size"] = image_size
        _write_stats(file, stats)
        for episode_index in tqdm(range(dataset.meta.total_episodes), desc="export", unit="episode"):
            group = _write_episode(file, dataset, episode_index, image_size, cameras, stats)
            if episode_index in split_of:
                group.attrs["split"] = split_of[episode_index]
    return path


def megabytes(path: Path) -> float:
    """Disk size of a file, or of every file under a folder: to compare an export with its dataset."""
    path = Path(path)
    files = [path] if path.is_file() else [file for file in path.rglob("*") if file.is_file()]
    return sum(file.stat().st_size for file in files) / 1e6


def load_hdf5_stats(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """The statistics an export was normalized with, in :func:`normalization_stats`' form."""
    with h5py.File(path, "r") as file:
        return {key: {name: value[()] for name, value in file["stats"][key].items()} for key in (STATE, ACTION)}


def load_hdf5_episode(path: Path, episode_index: int) -> dict:
    """Read one exported episode back: arrays keyed like :func:`course_lib.datasets.episode_frames`.

    Images come back at the export's ``image_size``, resized here if the file keeps them smaller.
    """
    with h5py.File(path, "r") as file:
        group = file[episode_group_name(episode_index)]
        size = int(file.attrs["image_size"])
        return {
            "state": group["observation/state"][()],
            "action": group["action"][()],
            "action_normalized": group["action_normalized"][()],
            "images": {camera: center_crop_resize(images[()], size)
                       for camera, images in group.get("observation/images", {}).items()},
            "task": group.attrs["task"],
            "split": group.attrs.get("split"),
        }
