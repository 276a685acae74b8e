"""Inspect, validate and split: course_lib.datasets on a tiny synthetic SO-100 recording."""

from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import FPS, IMAGE_SHAPE, JOINTS, TASKS, make_synthetic_dataset, so100_features
from lerobot.datasets import LeRobotDataset

from course_lib import datasets as ds
from course_lib.datasets import validation as ds_validation


@pytest.fixture(scope="module")
def broken_dataset(tmp_path_factory: pytest.TempPathFactory) -> LeRobotDataset:
    root = tmp_path_factory.mktemp("broken") / "dataset"
    make_synthetic_dataset(root, episodes_per_task=2, defects={0: "nan_state", 1: "wrong_action", 2: "no_task"})
    return ds.load_local_dataset(root)


def test_load_local_dataset_reads_a_recording(good_root: Path) -> None:
    dataset = ds.load_local_dataset(good_root)
    assert dataset.num_episodes == 6


def test_load_local_dataset_names_a_missing_folder(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="No dataset folder.*nowhere.*resume"):
        ds.load_local_dataset(missing)
    assert not missing.exists(), "checking must not create the folder"


def test_load_local_dataset_names_the_missing_part(tmp_path: Path) -> None:
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text('{"codebase_version": "v3.0"}')
    with pytest.raises(FileNotFoundError, match="missing meta/tasks.parquet, meta/episodes, data"):
        ds.load_local_dataset(tmp_path)


def test_summary_counts_episodes_frames_and_tasks(good_dataset: LeRobotDataset) -> None:
    summary = ds.summarize(good_dataset)
    assert (summary["episodes"], summary["frames"], summary["fps"]) == (6, 6 * 36, FPS)
    assert summary["episodes_per_task"] == {task: 3 for task in TASKS}
    assert summary["features"]["observation.images.front"]["shape"] == IMAGE_SHAPE
    assert summary["features"]["action"] == {"dtype": "float32", "shape": (6,), "names": JOINTS}
    assert summary["cameras"] == ["front", "wrist"]


def test_print_summary_lists_tasks(good_dataset: LeRobotDataset, capsys: pytest.CaptureFixture) -> None:
    ds.print_summary(good_dataset)
    assert "6 episodes, 216 frames at 30 fps" in capsys.readouterr().out


def test_episode_frames_reads_one_episode(good_dataset: LeRobotDataset) -> None:
    assert ds.episode_lengths(good_dataset).tolist() == [36] * 6
    frames = ds.episode_frames(good_dataset, 2, cameras=("front",))
    assert frames["state"].shape == frames["action"].shape == (36, 6)
    np.testing.assert_allclose(frames["timestamp"], np.arange(36) / FPS, atol=1e-6)
    assert frames["images"]["front"].shape == (36, *IMAGE_SHAPE)
    assert frames["images"]["front"].dtype == np.uint8


def test_normalization_stats_come_from_the_metadata(good_dataset: LeRobotDataset, tmp_path: Path) -> None:
    stats = ds.normalization_stats(good_dataset)
    assert set(stats) == {"observation.state", "action"}
    for group in stats.values():
        assert set(group) == set(ds.STAT_NAMES)
        assert all(value.shape == (6,) for value in group.values())
    np.testing.assert_array_equal(stats["action"]["q99"], good_dataset.meta.stats["action"]["q99"])
    assert ds.stats_path(good_dataset) == good_dataset.root / "course_stats.json"
    ds.save_stats(stats, tmp_path / ds.STATS_FILENAME)
    loaded = ds.load_stats(tmp_path / ds.STATS_FILENAME)
    for key, group in stats.items():
        for name, value in group.items():
            np.testing.assert_array_equal(loaded[key][name], value)


def test_normalization_stats_recomputed_when_missing(
    good_dataset: LeRobotDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(good_dataset.meta, "stats", None)
    stats = ds.normalization_stats(good_dataset)
    actions = np.concatenate([ds.episode_frames(good_dataset, i)["action"] for i in range(6)])
    np.testing.assert_allclose(stats["action"]["max"], actions.max(axis=0))
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(axis=0), rtol=1e-5)


def test_validation_passes_on_good_data(good_dataset: LeRobotDataset) -> None:
    report = ds.validate_episodes(good_dataset, n=4, seed=1)
    assert report.ok, str(report)
    assert len(report.episodes) == 4
    assert "deg at lag 2" in report.episodes[0].results["tracking"][1]
    assert "all checks passed" in str(report)


def test_validation_names_the_failing_check(broken_dataset: LeRobotDataset) -> None:
    report = ds.validate_episodes(broken_dataset, n=10)
    assert not report.ok
    assert report.failed_episodes() == {0: ["finite"], 1: ["tracking"], 2: ["task"]}
    table = str(report)
    assert "episode 1: tracking" in table and "FAIL" in table


def test_validation_reports_a_video_shorter_than_its_rows(good_dataset: LeRobotDataset, monkeypatch) -> None:
    # What decoding raises when an encoder dropped frames under load: a failed check, not a crash.
    def short_video(*args, **kwargs):
        raise IndexError("Invalid frame index=212 for streamIndex=0; must be less than 212")

    monkeypatch.setattr(ds_validation, "decode_camera", short_video)
    report = ds.validate_episodes(good_dataset, n=1)
    assert not report.ok and report.episodes[0].failed() == ["images"]
    assert "re-record this episode" in report.episodes[0].results["images"][1]


def test_validation_counts_the_decoded_frames_of_each_camera(tmp_path: Path) -> None:
    root = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, defects={1: "lost_frame"})
    report = ds.validate_episodes(ds.load_local_dataset(root), n=4)
    assert report.failed_episodes() == {1: ["video_frames"]}  # the shape check decodes 2 frames: it passes
    detail = report.episodes[1].results["video_frames"][1]
    assert "episode 1: the front video has 35 frames for 36 rows" in detail and "wrist" not in detail


def test_validation_refuses_frames_that_drift_from_their_rows(good_dataset: LeRobotDataset, monkeypatch) -> None:
    decoded_frame_times = ds.decoded_frame_times
    monkeypatch.setattr(ds_validation, "decoded_frame_times", lambda *args: decoded_frame_times(*args) + 0.02)
    report = ds.validate_episodes(good_dataset, n=1)
    assert report.episodes[0].failed() == ["video_frames"]
    detail = report.episodes[0].results["video_frames"][1]
    assert "front frames are up to 0.0200 s from their rows' timestamps" in detail


def test_validation_catches_what_a_desynchronised_recording_leaves(tmp_path: Path) -> None:
    """A repeated scene, an episode that continues the previous one, one cut mid-task, a scene re-laid."""
    defects = {1: "duplicate", 2: "not_home", 3: "cut_mid_task", 4: "scene_relaid"}
    dataset = ds.load_local_dataset(make_synthetic_dataset(tmp_path / "desynced", defects=defects))
    report = ds.validate_episodes(dataset, n=10)
    assert report.failed_episodes() == {1: ["distinct"], 2: ["starts_home"], 3: ["task_done"], 4: ["continuity"]}
    table = str(report)
    assert "repeats episode 0" in table and "still holds the object" in table and "teleported" in table


def test_validation_of_a_real_arm_can_skip_the_home_pose(good_dataset: LeRobotDataset) -> None:
    report = ds.validate_episodes(good_dataset, n=1, config=ds.ValidationConfig(home_pose=None))
    assert report.episodes[0].results["starts_home"] == (True, "not checked (home_pose=None)")


def test_validation_length_range_is_configurable(good_dataset: LeRobotDataset) -> None:
    report = ds.validate_episodes(good_dataset, n=2, config=ds.ValidationConfig(min_seconds=2.0))
    assert all(check.failed() == ["length"] for check in report.episodes)


def test_split_is_stratified_and_episode_disjoint() -> None:
    tasks = {episode: TASKS[episode % 2] for episode in range(20)}
    split = ds.split_episodes(_FakeDataset(tasks), val_fraction=0.1, seed=3)
    assert not set(split.train) & set(split.val)
    assert sorted(split.train + split.val) == list(range(20))
    assert sorted(tasks[e] for e in split.val) == sorted(TASKS), "one validation episode per task"


def test_split_keeps_one_validation_episode_per_small_task(good_dataset: LeRobotDataset, tmp_path: Path) -> None:
    split = ds.split_episodes(good_dataset, val_fraction=0.1)
    per_task = ds.episode_tasks(good_dataset)
    assert sorted(per_task[e] for e in split.val) == sorted(TASKS)
    ds.save_split(split, tmp_path / ds.SPLIT_FILENAME)
    assert ds.load_split(tmp_path / ds.SPLIT_FILENAME) == split
    assert ds.split_path(good_dataset) == good_dataset.root / "course_split.json"


def test_split_refuses_a_task_with_one_episode() -> None:
    with pytest.raises(ValueError, match="'lonely task' \\(1 episode\\).*at least 2 episodes"):
        ds.split_episodes(_FakeDataset({0: "lonely task", 1: TASKS[0], 2: TASKS[0]}))


def test_split_refuses_an_empty_dataset(tmp_path: Path) -> None:
    empty = LeRobotDataset.create("course/empty", fps=FPS, features=so100_features(), root=tmp_path / "empty")
    with pytest.raises(ValueError, match="no episodes to split"):
        ds.split_episodes(empty)


class _FakeDataset:
    """Just the episode metadata split_episodes reads, to test many episodes without recording them."""

    def __init__(self, tasks: dict[int, str]) -> None:
        self.root = Path("fake")
        episodes = {"episode_index": list(tasks), "tasks": [[task] for task in tasks.values()]}
        self.meta = type("Meta", (), {"episodes": episodes})()
