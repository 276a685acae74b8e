"""The course VLA as LeRobot policy ``course_vla``: exported once, then run by LeRobot's own CLIs unchanged."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from course_lib.deploy.policies import load_chunk_policy
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.lerobot_policy import export
from course_lib.vla.lerobot_policy.modeling_course_vla import CourseVLAPolicy
from course_lib.vla.policy import VLAPolicy
from course_lib.vla.train import VLATrainConfig, train_vla

TASK = "pick the red cube and place it in the bin"
CHUNK = 4
ENVIRONMENT = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def run(good_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny VLA run (two training steps: seconds), exported into its own folder as a learner does."""
    folder = tmp_path_factory.mktemp("vla") / "run"
    train_vla(VLATrainConfig(output_dir=folder, regime="pretrain", dataset_roots=[good_root],
                             model=BaseModelConfig.tiny(), batch_size=4, steps=2, warmup_steps=0, eval_every=2,
                             max_val_frames=8, chunk_size=CHUNK, cache_dir=folder.parent / "cache"), progress=False)
    assert export.main([str(folder)]) == 0
    return folder


def lerobot_cli(name: str, *flags: str, tmp_path: Path) -> str:
    """Run one of LeRobot's CLIs as a learner types it; its whole output, after checking it succeeded."""
    environment = {**ENVIRONMENT, "HF_LEROBOT_HOME": str(tmp_path / "home"),
                   "HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}
    done = subprocess.run([str(Path(sys.executable).with_name(name)), *flags], capture_output=True, text=True,
                          env=environment, cwd=tmp_path, timeout=300)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-3000:]
    return output


def test_lerobot_eval_runs_the_exported_run_to_its_report(run, tmp_path):
    output = lerobot_cli("lerobot-eval", f"--policy.path={run}", "--policy.device=cpu", "--env.type=so100_sim",
                         "--env.observation_height=96", "--env.observation_width=128", "--env.episode_length=6",
                         "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}",
                         tmp_path=tmp_path)
    assert "Overall Aggregated Metrics" in output and (tmp_path / "eval/eval_info.json").is_file()


def test_the_printed_lerobot_eval_writes_into_the_workspace(run, tmp_path, monkeypatch):
    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path / "workspace"))
    command = next(line for line in export.usage(run).splitlines() if "lerobot-eval" in line)
    assert f"--output_dir={tmp_path / 'workspace' / 'eval'}" in command


def test_lerobot_rollout_drives_the_simulated_arm(run, tmp_path):
    output = lerobot_cli("lerobot-rollout", "--strategy.type=base", f"--policy.path={run}", "--robot.type=so100_sim",
                         "--robot.cameras={front: {type: so100_sim_camera, width: 128, height: 96}}", f"--task={TASK}",
                         "--duration=1", "--display_data=false", "--play_sounds=false", tmp_path=tmp_path)
    assert "type=course_vla" in output and "Rollout finished" in output


def lerobot_loaded(folder: Path):
    """The policy and processors, loaded the way lerobot-eval loads them."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(folder)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(folder, config=config)
    return (policy, *make_pre_post_processors(config, pretrained_path=folder,
                                              preprocessor_overrides={"device_processor": {"device": "cpu"}}))


def test_select_action_gives_the_actions_of_vla_policy(run):
    policy, preprocessor, postprocessor = lerobot_loaded(run)
    assert isinstance(policy, CourseVLAPolicy)
    reference = VLAPolicy.from_folder(run)
    reference.reset(1)
    policy.reset()
    rng = np.random.default_rng(0)
    for _ in range(CHUNK + 1):  # through one refill of the action queue
        frame = rng.integers(0, 256, (1, 96, 128, 3), dtype=np.uint8)
        state = rng.uniform(-20, 20, (1, 6)).astype(np.float32)
        batch = {"observation.images.front": torch.from_numpy(frame).permute(0, 3, 1, 2).float() / 255,
                 "observation.state": torch.from_numpy(state), "task": [TASK]}
        with torch.inference_mode():
            action = postprocessor(policy.select_action(preprocessor(batch))).numpy()
        assert action.shape == (1, 6) and np.isfinite(action).all()
        np.testing.assert_array_equal(action, reference.act({"front": frame, "state": state}, [TASK]))
    with torch.inference_mode():
        assert policy.predict_action_chunk(preprocessor(batch)).shape == (1, CHUNK, 6)


def test_an_export_elsewhere_is_found_by_lerobot_and_the_deploy_server(run, tmp_path):
    folder = export.export_lerobot_folder(run / "best", tmp_path / "exported")
    assert lerobot_loaded(folder)[0].vla.chunk_size == CHUNK
    served = load_chunk_policy("vla", folder)
    chunk = served.predict_chunk({"front": np.zeros((96, 128, 3), np.uint8), "state": np.zeros(6, np.float32)}, TASK)
    assert chunk.shape == (CHUNK, 6)


def test_the_server_serves_the_vla_as_lerobots_policy_with_the_models_own_chunk(run):
    """One wrapper serves every policy: the VLA goes through LeRobot's interface, and its chunk is VLAPolicy's."""
    served = load_chunk_policy("vla", run / "best")  # a model folder, not exported: exported on the fly
    assert served.name == "course_vla" and served.chunk_size == CHUNK
    assert served.features["front"]["shape"] == [None, None, 3]  # the VLA resizes any frame itself
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    state = rng.uniform(-20, 20, 6).astype(np.float32)
    chunk = served.predict_chunk({"front": frame, "state": state}, TASK)
    reference = VLAPolicy.from_folder(run / "best").generate(frame[None], [TASK], state[None])[0]
    np.testing.assert_array_equal(chunk, reference.astype(np.float32))  # LeRobot's actions are float32


def test_a_folder_that_is_not_a_run_gets_one_line_naming_the_fix(run, tmp_path, capsys):
    assert export.main([str(tmp_path)]) == 2
    error = capsys.readouterr().err.splitlines()[0]
    assert "not a course VLA run" in error and "python -m course_lib.vla.train" in error
    with pytest.raises(ValueError, match="--output <new folder>"):
        export.export_lerobot_folder(run / "best")  # a model folder: its config.json is transformers'
    with pytest.raises(ValueError, match="would overwrite"):
        export.export_lerobot_folder(run, run / "best")


def test_a_moved_export_says_to_export_again(run, tmp_path):
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "config.json").write_text((run / "config.json").read_text())  # its best/ stayed behind
    with pytest.raises(FileNotFoundError, match="course_lib.vla.lerobot_policy.export <run>` again"):
        CourseVLAPolicy.from_pretrained(moved)


def test_lerobot_train_is_refused_with_the_course_command():
    from lerobot.policies import get_policy_class
    from lerobot.policies.factory import make_policy_config

    with pytest.raises(ValueError, match="python -m course_lib.vla.train"):
        get_policy_class("course_vla")(make_policy_config("course_vla", device="cpu"))
