from pathlib import Path

import pytest

from course_lib.config import SCALES, SIZES, CourseConfig, load_config


def test_scale_comes_from_environment(monkeypatch):
    monkeypatch.setenv("COURSE_SCALE", "full")
    assert load_config().scale == "full"
    assert load_config().sizes == SIZES["full"]


def test_default_scale_is_workshop(monkeypatch):
    monkeypatch.delenv("COURSE_SCALE", raising=False)
    assert load_config().scale == "workshop"


def test_every_scale_has_sizes_and_they_grow():
    assert set(SIZES) == set(SCALES)
    assert SIZES["smoke"].image_width < SIZES["workshop"].image_width <= SIZES["full"].image_width
    assert SIZES["smoke"].min_free_disk_gb < SIZES["workshop"].min_free_disk_gb < SIZES["full"].min_free_disk_gb


def test_unknown_scale_names_the_valid_ones(monkeypatch):
    monkeypatch.setenv("COURSE_SCALE", "huge")
    with pytest.raises(ValueError, match="smoke, workshop, full"):
        load_config()


def test_hardware_without_port_explains_the_fix(monkeypatch):
    monkeypatch.setenv("COURSE_HARDWARE", "1")
    monkeypatch.delenv("COURSE_ROBOT_PORT", raising=False)
    with pytest.raises(ValueError, match="COURSE_ROBOT_PORT"):
        load_config()


def test_bad_flag_value_is_rejected(monkeypatch):
    monkeypatch.setenv("COURSE_HARDWARE", "maybe")
    with pytest.raises(ValueError, match="use 1 or 0"):
        load_config()


def test_hub_offline_follows_hf_variable(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert load_config().hub_offline
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert not load_config().hub_offline


def test_workspace_folders_are_created(tmp_path, monkeypatch):
    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path / "ws"))
    config = load_config()
    config.ensure_workspace()
    assert config.datasets_dir.is_dir() and config.checkpoints_dir.is_dir() and config.logs_dir.is_dir()


def test_unwritable_workspace_says_how_to_fix(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(PermissionError, match="COURSE_WORKSPACE"):
        CourseConfig(workspace=blocker / "ws").ensure_workspace()


def test_default_workspace_is_gitignored_folder_in_checkout():
    workspace = CourseConfig().workspace
    root = Path(__file__).resolve().parent.parent
    assert workspace == root / "workspace"
    assert "workspace/" in (root / ".gitignore").read_text().splitlines()
