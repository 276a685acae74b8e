import os
import subprocess
import sys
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


def test_hub_offline_is_the_default_when_unset(monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    assert load_config().hub_offline


@pytest.mark.parametrize(("value", "expected"), [(None, "True"), ("0", "False")])
def test_importing_course_lib_makes_huggingface_hub_offline_unless_set(value, expected):
    """A fresh interpreter, as a `jupyter lab` kernel is: the hub library must see the course default."""
    environment = {key: val for key, val in os.environ.items() if key != "HF_HUB_OFFLINE"}
    if value is not None:
        environment["HF_HUB_OFFLINE"] = value
    probe = "import course_lib, huggingface_hub.constants as c; print(c.HF_HUB_OFFLINE)"
    run = subprocess.run([sys.executable, "-c", probe], env=environment, capture_output=True, text=True, check=True)
    assert run.stdout.strip() == expected


def test_simulated_arm_keeps_its_calibration_in_the_workspace(tmp_path):
    environment = CourseConfig(workspace=tmp_path).lerobot_cli_environment()
    assert environment == {"HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}


def test_real_arm_keeps_lerobots_calibration_folder(tmp_path):
    """lerobot-calibrate saved to LeRobot's default (or the learner's HF_LEROBOT_CALIBRATION): don't redirect it."""
    real_arm = CourseConfig(hardware=True, robot_port="/dev/ttyACM1", workspace=tmp_path)
    assert real_arm.lerobot_cli_environment() == {}


def test_no_scale_trains_the_single_task_policy_on_fewer_than_200_demonstrations():
    """Measured: camera ACT 21/100 with 50 demonstrations, 70/100 with 200 (config.Sizes.single_task_episodes)."""
    assert SIZES["full"].single_task_episodes >= SIZES["workshop"].single_task_episodes >= 200


def test_lerobot_record_episodes_fit_the_expert_leaders_demonstration():
    from course_lib.teleoperators.sim_leaders import MIN_EPISODE_TIME_S

    assert all(sizes.lerobot_record_episode_s >= MIN_EPISODE_TIME_S for sizes in SIZES.values())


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


def test_require_at_least_names_the_first_setting_too_small():
    from dataclasses import dataclass

    from course_lib.checks import require_at_least

    @dataclass
    class Sizes:
        steps: int = 3
        batch_size: int = 0
        eval_every: int = -1

    require_at_least(Sizes(batch_size=1, eval_every=1), ("steps", "batch_size", "eval_every"))
    with pytest.raises(ValueError, match=r"^batch_size must be at least 1, got 0\.$"):
        require_at_least(Sizes(), ("steps", "batch_size", "eval_every"))
    with pytest.raises(ValueError, match="steps must be at least 4, got 3"):
        require_at_least(Sizes(), ("steps",), minimum=4)
