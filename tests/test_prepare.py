"""VLA preparation: square crops, q01/q99 action scaling, and the HDF5 export round trip."""

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from course_lib import prepare
from course_lib.datasets import episode_frames, normalization_stats, split_episodes

STATS = {"action": {"q01": np.array([-10.0, 0.0]), "q99": np.array([10.0, 100.0])}}


def striped_image() -> np.ndarray:
    """96×128 frame: 16-pixel red bands at the sides (cropped away), green centre square."""
    image = np.zeros((96, 128, 3), dtype=np.uint8)
    image[:, :16] = image[:, -16:] = (255, 0, 0)
    image[:, 16:-16] = (0, 255, 0)
    return image


def test_center_crop_keeps_the_centre_and_the_shape() -> None:
    out = prepare.center_crop_resize(striped_image())
    assert out.shape == (256, 256, 3) and out.dtype == np.uint8
    assert (out == (0, 255, 0)).all(), "the side bands must be cropped, not squeezed in"


def test_center_crop_works_on_torch_chw_batches() -> None:
    batch = torch.from_numpy(np.stack([striped_image()] * 2)).permute(0, 3, 1, 2).float() / 255
    out = prepare.center_crop_resize(batch, size=64)
    assert out.shape == (2, 3, 64, 64)
    torch.testing.assert_close(out[:, 1], torch.ones(2, 64, 64))


def test_normalize_maps_q01_q99_to_minus_one_plus_one_and_clips() -> None:
    actions = np.array([[-10.0, 0.0], [10.0, 100.0], [0.0, 50.0], [30.0, -50.0]])
    normalized = prepare.normalize_actions(actions, STATS)
    np.testing.assert_allclose(normalized, [[-1, -1], [1, 1], [0, 0], [1, -1]])
    assert prepare.normalize_actions(actions, STATS, clip=False)[3, 0] == pytest.approx(3.0)


def test_unnormalize_inverts_normalize() -> None:
    actions = np.random.default_rng(0).uniform([-10, 0], [10, 100], size=(50, 2))
    np.testing.assert_allclose(prepare.unnormalize_actions(prepare.normalize_actions(actions, STATS), STATS), actions)


def test_normalize_survives_a_joint_that_never_moves() -> None:
    flat = {"action": {"q01": np.array([5.0]), "q99": np.array([5.0])}}
    normalized = prepare.normalize_actions(np.array([[5.0]]), flat)
    assert np.isfinite(normalized).all()
    np.testing.assert_allclose(prepare.unnormalize_actions(normalized, flat), [[5.0]])


@pytest.fixture(scope="module")
def exported(good_dataset: LeRobotDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: F811
    path = tmp_path_factory.mktemp("export") / "episodes.h5"
    split = split_episodes(good_dataset)
    return prepare.export_hdf5(good_dataset, path, split=split, image_size=64, cameras=("front", "wrist"))


def test_hdf5_round_trip_equals_the_source(good_dataset: LeRobotDataset, exported: Path) -> None:  # noqa: F811
    source = episode_frames(good_dataset, 1, cameras=("front", "wrist"))
    episode = prepare.load_hdf5_episode(exported, 1)
    np.testing.assert_array_equal(episode["state"], source["state"])
    np.testing.assert_array_equal(episode["action"], source["action"])
    stats = normalization_stats(good_dataset)
    expected = prepare.normalize_actions(source["action"], stats)
    np.testing.assert_allclose(episode["action_normalized"], expected, atol=1e-6)
    for camera in ("front", "wrist"):
        assert episode["images"][camera].shape == (36, 64, 64, 3)
        expected = prepare.center_crop_resize(source["images"][camera], 64)
        np.testing.assert_array_equal(episode["images"][camera], expected)
    assert episode["task"] == "pick the blue cube and place it in the bin"
    assert episode["split"] in {"train", "val"}


def test_hdf5_export_holds_every_episode_and_the_stats(good_dataset: LeRobotDataset, exported: Path) -> None:  # noqa: F811
    with h5py.File(exported) as file:
        assert len([name for name in file if name.startswith("episode_")]) == 6
        assert file["episode_000000/observation/images/front"].compression == "gzip"
    stats = prepare.load_hdf5_stats(exported)
    np.testing.assert_array_equal(stats["action"]["q01"], normalization_stats(good_dataset)["action"]["q01"])


def test_hdf5_never_stores_more_pixels_than_the_camera_recorded(
    good_dataset: LeRobotDataset, tmp_path: Path  # noqa: F811
) -> None:
    """96×128 frames exported for 256×256 are kept as 96×96 crops and come back at 256×256, bit for bit."""
    path = prepare.export_hdf5(good_dataset, tmp_path / "small.h5", image_size=256)
    with h5py.File(path) as file:
        assert file["episode_000002/observation/images/front"].shape[1:] == (96, 96, 3)
        assert file.attrs["image_size"] == 256
    source = episode_frames(good_dataset, 2, cameras=("front",))["images"]["front"]
    images = prepare.load_hdf5_episode(path, 2)["images"]["front"]
    np.testing.assert_array_equal(images, prepare.center_crop_resize(source, 256))


def test_megabytes_of_a_file_and_of_a_folder(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.bin").write_bytes(b"x" * 1_500_000)
    (tmp_path / "b.bin").write_bytes(b"x" * 500_000)
    assert prepare.megabytes(tmp_path / "b.bin") == pytest.approx(0.5)
    assert prepare.megabytes(tmp_path) == pytest.approx(2.0)
