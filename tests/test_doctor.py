import os
import subprocess
import sys

import torch
from packaging.requirements import Requirement

from course_lib import doctor
from course_lib.config import CourseConfig


def test_every_check_prints_one_status_line():
    results = doctor.run_checks(CourseConfig(scale="smoke", hub_offline=True))
    assert {"Python", "torch", "lerobot", "mujoco", "CUDA", "Headless rendering", "FFmpeg", "Disk space", "Model hub"} <= {
        r.name for r in results
    }
    for result in results:
        assert result.line()[0] in "✓✗!"


def test_this_environment_passes_the_required_checks():
    failed = [r.line() for r in doctor.run_checks(CourseConfig(scale="smoke", hub_offline=True)) if r.required and not r.ok]
    assert not failed


def test_wrong_version_is_reported_with_a_fix():
    result = doctor.check_package(Requirement("numpy==0.0.1"))
    assert not result.ok and "make setup" in result.fix


def test_cpu_torch_on_a_gpu_machine_is_caught(monkeypatch):
    monkeypatch.setattr(doctor, "nvidia_gpu_names", lambda: ["NVIDIA GeForce RTX 4090"])
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    result = doctor.check_cuda()
    assert not result.ok
    assert "--index-url" in result.fix and "torch==" in result.fix


def test_cpu_machine_without_gpu_is_fine(monkeypatch):
    monkeypatch.setattr(doctor, "nvidia_gpu_names", lambda: [])
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert doctor.check_cuda().ok


def test_broken_renderer_fails_the_command_with_the_fix():
    env = {**os.environ, "MUJOCO_GL": "no-such-backend"}
    run = subprocess.run([sys.executable, "-m", "course_lib.doctor"], env=env, capture_output=True, text=True)
    assert run.returncode == 1
    assert "✗ Headless rendering" in run.stdout
    assert "MUJOCO_GL=egl" in run.stdout


def test_too_little_disk_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(doctor.shutil, "disk_usage", lambda path: type("Usage", (), {"free": 10**8})())
    result = doctor.check_disk(CourseConfig(scale="workshop", workspace=tmp_path))
    assert not result.ok and "COURSE_WORKSPACE" in result.fix


def test_offline_hub_is_not_a_failure():
    assert doctor.check_hub(CourseConfig(hub_offline=True)).ok


def test_a_bad_setting_is_one_line_and_exit_2_with_the_traceback_on_request():
    env = {**os.environ, "COURSE_SCALE": "huge"}
    run = subprocess.run([sys.executable, "-m", "course_lib.doctor"], env=env, capture_output=True, text=True)
    assert run.returncode == 2 and run.stderr.startswith("error: ") and "huge" in run.stderr
    assert "Traceback" not in run.stderr
    debug = subprocess.run([sys.executable, "-m", "course_lib.doctor", "--traceback"], env=env,
                           capture_output=True, text=True)
    assert debug.returncode == 1 and "Traceback" in debug.stderr
