"""``lerobot-eval`` itself, as a learner types it, on a tiny course checkpoint in the simulator."""

import os
import subprocess
import sys
from pathlib import Path

from dataset_fixtures import make_synthetic_dataset

from course_lib import train as training


def test_lerobot_eval_with_asynchronous_envs_runs_to_its_report(tmp_path):
    # Asynchronous envs run each sub-env in a worker process; LeRobot asks them for
    # ``task_description`` and a worker that cannot answer shuts down, killing the evaluation.
    root = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, n_frames=32)
    config = training.preset("smoke", "act", root, tmp_path / "run", steps=2, eval_every=2, device="cpu",
                             features=("observation.state", "observation.images.front"), min_val_frames=10)
    training.train(config)
    command = [
        str(Path(sys.executable).with_name("lerobot-eval")),
        f"--policy.path={tmp_path / 'run/checkpoints/last/pretrained_model'}", "--policy.device=cpu",
        "--env.type=so100_sim", "--env.observation_height=96", "--env.observation_width=128",
        "--env.episode_length=4", "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=true",
        f"--output_dir={tmp_path / 'eval'}",
    ]
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=300)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-3000:]
    assert "async=True" in output and "Overall Aggregated Metrics" in output
    assert "task_description" not in output  # no worker ever failed to answer
    assert (tmp_path / "eval/eval_info.json").is_file()
