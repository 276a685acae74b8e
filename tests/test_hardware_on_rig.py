"""The hardware switch, executed: notebooks 00, 02 and 04 with ``COURSE_HARDWARE=1`` on the simulated rig.

The rig serves Feetech servo buses on virtual serial ports, so the cells a learner with an arm runs go
through LeRobot's real ``so100_follower`` / ``so100_leader`` drivers here: the doctor's arm check,
``lerobot-record`` with the leader arm, ``lerobot-rollout`` of the trained policy.
"""

import time
from pathlib import Path

import pytest

from course_lib.calibration import calibrate_with_scripted_hand
from course_lib.datasets import load_local_dataset, validate_episodes
from course_lib.run_course import run_notebook
from course_lib.sim.rig import start_rig
from course_lib.sim.rig.settings import load_factor, load_settings

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


CALIBRATION_TIMEOUT_S = 120.0  # on an idle machine: stretched by the load


@pytest.fixture(scope="module")
def calibrated_rig(tmp_path_factory):
    """A rig in the workspace's default place (where its cameras look), started as the README starts it
    (``--leader expert``), both arms calibrated by ``lerobot-calibrate``; and the workspace. The follower
    is calibrated while the expert demonstrates; the leader, which the expert holds, with the hand."""
    workspace = tmp_path_factory.mktemp("workspace")
    calibration_dir = workspace / "calibration"
    with start_rig(state_dir=workspace / "rig", leader="expert") as rig:
        calibrate_with_scripted_hand("robot", rig.follower_port, "follower", rig.client, calibration_dir,
                                     timeout_s=CALIBRATION_TIMEOUT_S * load_factor())
        rig.client.leader("hand")
        calibrate_with_scripted_hand("teleop", rig.leader_port, "leader", rig.client, calibration_dir,
                                     timeout_s=CALIBRATION_TIMEOUT_S * load_factor())
        # The notebooks record a fresh rig's scenes, however many the expert laid out before the hand came.
        rig.client.scene(seed=load_settings().scene_seed)
        rig.client.leader("expert")
        yield rig, workspace


@pytest.mark.parametrize("name", ["00_setup", "02_record", "04_finetune"])
def test_hardware_cells_run_through_lerobots_real_drivers(calibrated_rig, name, tmp_path, monkeypatch):
    rig, workspace = calibrated_rig
    for variable, value in {"COURSE_HARDWARE": "1", "COURSE_ROBOT_PORT": rig.follower_port,
                            "COURSE_LEADER_PORT": rig.leader_port, "COURSE_CAMERA_TYPE": "so100_rig",
                            "HF_LEROBOT_CALIBRATION": str(workspace / "calibration"), "COURSE_SCALE": "smoke",
                            "COURSE_WORKSPACE": str(workspace)}.items():
        monkeypatch.setenv(variable, value)
    run = run_notebook(NOTEBOOKS / f"{name}.ipynb", tmp_path / "executed", time.perf_counter(), timeout_s=600)
    assert run.error is None, f"{name} failed in cell {run.failed_cell}: {run.error}"
    if name == "02_record":  # what lerobot-record took from the leader arm is a whole, clean demonstration
        report = validate_episodes(load_local_dataset(workspace / "datasets" / "lerobot_record_demo"))
        assert report.ok, report
