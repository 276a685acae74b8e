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

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


@pytest.fixture(scope="module")
def calibrated_rig(tmp_path_factory):
    """A rig in the workspace's default place (where its cameras look), both arms calibrated by
    ``lerobot-calibrate``, the leader then driven by the scripted expert; and the workspace."""
    workspace = tmp_path_factory.mktemp("workspace")
    with start_rig(state_dir=workspace / "rig") as rig:
        for kind, port, arm_id in (("robot", rig.follower_port, "follower"), ("teleop", rig.leader_port, "leader")):
            calibrate_with_scripted_hand(kind, port, arm_id, rig.client, workspace / "calibration")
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
