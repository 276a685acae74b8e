"""lerobot-calibrate on the simulated rig, answered by the scripted hand; the files and readings it gives."""

import json
from concurrent.futures import ThreadPoolExecutor

import pytest

from course_lib.calibration import (
    TOLERANCES,
    apply_calibration,
    calibrate_with_scripted_hand,
    calibration_path,
    factory_calibration,
    load_calibration,
    make_follower,
    make_leader,
    reading_errors,
    shifted_calibration,
    still_reading,
    terminal_screen,
)
from course_lib.calibration.exercises import check_degrees, check_sabotaged_joint, sabotage_one_joint
from course_lib.hardware import FOLLOWER_ID, LEADER_ID
from course_lib.sim.rig import start_rig


@pytest.fixture(scope="module")
def calibration_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("calibration")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with start_rig(tmp_path_factory.mktemp("rig"), extra_args=["--reset"]) as running:
        yield running


@pytest.fixture(scope="module")
def runs(rig, calibration_dir):
    """Both arms calibrated at once: the two sweeps take wall-clock time, not CPU."""
    jobs = {"robot": (rig.follower_port, FOLLOWER_ID), "teleop": (rig.leader_port, LEADER_ID)}
    with ThreadPoolExecutor(2) as pool:
        futures = {kind: pool.submit(calibrate_with_scripted_hand, kind, port, arm_id, rig.client, calibration_dir)
                   for kind, (port, arm_id) in jobs.items()}
        return {kind: future.result() for kind, future in futures.items()}


@pytest.fixture
def follower(rig, calibration_dir, runs):
    device = make_follower(rig.follower_port, FOLLOWER_ID, calibration_dir)
    device.connect(calibrate=False)
    yield device
    device.disconnect()


@pytest.fixture
def leader(rig, calibration_dir, runs):
    device = make_leader(rig.leader_port, LEADER_ID, calibration_dir)
    device.connect(calibrate=False)
    yield device
    device.disconnect()


def test_lerobot_calibrate_saves_the_files_lerobot_loads_on_connect(runs, calibration_dir, follower, leader):
    assert runs["robot"].path == calibration_path(calibration_dir, "robot", FOLLOWER_ID)
    assert runs["teleop"].path == calibration_path(calibration_dir, "teleop", LEADER_ID)
    assert "Calibration saved to" in runs["robot"].transcript
    assert follower.is_calibrated and leader.is_calibrated
    saved = load_calibration(runs["robot"].path, "robot", FOLLOWER_ID)
    assert saved["wrist_roll"].range_min == 0 and saved["wrist_roll"].range_max == 4095


def test_calibrated_arms_read_the_true_angles(rig, follower, leader):
    for name, device in (("follower", follower), ("leader", leader)):
        errors = reading_errors(device, rig.client)
        print(name, {motor: round(error, 3) for motor, error in errors.items()})
        assert all(errors[motor] < TOLERANCES[motor] for motor in errors), (name, errors)


def test_a_factory_fresh_calibration_reads_nonsense(rig, follower, runs):
    apply_calibration(follower, factory_calibration())
    try:
        reading, truth = still_reading(follower, rig.client)
        assert max(abs(reading[motor] - truth[motor]) for motor in reading) > 10
    finally:
        apply_calibration(follower, load_calibration(runs["robot"].path))


def test_enter_writes_the_saved_file_back_into_motors_that_lost_it(rig, calibration_dir, runs):
    follower = make_follower(rig.follower_port, FOLLOWER_ID, calibration_dir)
    follower.connect(calibrate=False)
    apply_calibration(follower, shifted_calibration(follower.calibration, 300))
    follower.disconnect()
    run = calibrate_with_scripted_hand("robot", rig.follower_port, FOLLOWER_ID, rig.client, calibration_dir,
                                       recalibrate=False)
    assert "Writing calibration file" in run.transcript
    restored = make_follower(rig.follower_port, FOLLOWER_ID, calibration_dir)  # a new driver reads the file again
    restored.connect(calibrate=False)
    try:
        assert restored.is_calibrated
    finally:
        restored.disconnect()


def test_an_unplugged_motor_fails_with_lerobots_message_not_a_hang(rig, calibration_dir, runs):
    rig.client.unplug("follower", "elbow_flex")
    try:  # a hang would end in the helper's TimeoutError, which is not the RuntimeError expected here
        with pytest.raises(RuntimeError, match=r"Missing motor IDs:\s+- 3"):
            calibrate_with_scripted_hand("robot", rig.follower_port, FOLLOWER_ID, rig.client, calibration_dir,
                                         timeout_s=60)
    finally:
        rig.client.plug("follower", "elbow_flex")


def test_the_exercises_accept_the_right_answers(follower, runs):
    calibration = load_calibration(runs["robot"].path)
    raw = follower.bus.sync_read("Present_Position", "elbow_flex", normalize=False)["elbow_flex"]
    elbow = calibration["elbow_flex"]
    assert check_degrees((raw - (elbow.range_min + elbow.range_max) / 2) * 360 / 4095, raw, elbow)
    assert not check_degrees(raw * 360 / 4095, raw, elbow)
    sabotage_one_joint(follower, calibration, seed=0)
    try:
        in_motors = follower.bus.read_calibration()
        spoiled = [motor for motor in calibration if in_motors[motor] != calibration[motor]]
        assert len(spoiled) == 1 and check_sabotaged_joint(spoiled[0], seed=0)
        assert not check_sabotaged_joint("gripper", seed=0) and not check_sabotaged_joint(None, seed=0)
    finally:
        apply_calibration(follower, calibration)


def test_missing_corrupt_and_foreign_files_name_the_fix(tmp_path):
    follower_file = calibration_path(tmp_path, "robot", FOLLOWER_ID)
    with pytest.raises(FileNotFoundError, match="lerobot-calibrate --robot.type=so100_follower"):
        load_calibration(follower_file, "robot", FOLLOWER_ID)
    follower_file.parent.mkdir(parents=True)
    follower_file.write_text('{"shoulder_pan": {"id": 1, "drive_mode": 0,')
    with pytest.raises(ValueError, match="not a LeRobot calibration file.*lerobot-calibrate"):
        load_calibration(follower_file, "robot", FOLLOWER_ID)
    good = {motor: vars(c) for motor, c in factory_calibration().items()}
    follower_file.write_text(json.dumps(good))
    assert load_calibration(follower_file, "robot", FOLLOWER_ID)["gripper"].range_max == 4095
    with pytest.raises(ValueError, match="so_follower 'follower', not of the so100_leader"):
        load_calibration(follower_file, "teleop", LEADER_ID)
    with pytest.raises(ValueError, match="not of the so100_follower 'other_arm'"):
        load_calibration(follower_file, "robot", "other_arm")
    follower_file.write_text(json.dumps({**good, "gripper": {**good["gripper"], "range_max": 0}}))
    with pytest.raises(ValueError, match="range of gripper is empty"):
        load_calibration(follower_file)


def test_terminal_screen_keeps_the_last_drawing_of_the_live_table():
    table = "\n---\nNAME | MIN\npan  | {:>4}\n"
    output = f"Recording\n{table.format(100)}\x1b[4A{table.format(7)}saved"
    assert terminal_screen(output) == "Recording\n\n---\nNAME | MIN\npan  |    7\nsaved"
