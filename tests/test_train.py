"""Training machinery on a tiny synthetic dataset: checkpoints, best selection, resume, bad input."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch
from dataset_fixtures import make_synthetic_dataset

from course_lib import train as training
from course_lib.train import loop as training_loop
from course_lib.datasets import Split, load_local_dataset, save_split, split_path

FEATURES = training.CAMERA_FEATURES


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("train") / "dataset")


def tiny(dataset_root: Path, output_dir: Path, **overrides) -> training.TrainConfig:
    settings = {"features": FEATURES, "device": "cpu", **overrides}
    return training.preset("smoke", "act", dataset_root, output_dir, **settings)


def test_early_stopping_stops_after_patience_evaluations_without_improvement():
    stopper = training.EarlyStopping(patience=3)
    for step, loss in enumerate([1.0, 0.8, 0.9, 0.85], start=1):
        stopper.update(step * 10, loss)
        assert not stopper.should_stop
    stopper.update(50, 0.95)
    assert stopper.should_stop and stopper.best_step == 20 and stopper.best_loss == 0.8


def test_train_writes_lerobot_checkpoints_and_links_the_best(dataset_root, tmp_path):
    result = training.train(tiny(dataset_root, tmp_path / "run"))
    assert result.final_step == 4 and result.stop_reason == "finished"
    assert [step for step, _ in result.val_losses] == [2, 4]
    best_step, best_loss = min(result.val_losses, key=lambda pair: pair[1])
    assert result.best_step == best_step and result.best_val_loss == best_loss
    best = (tmp_path / "run/checkpoints/best").resolve()
    assert best.name == f"{best_step:06d}"
    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json"):
        assert (best / "pretrained_model" / name).is_file(), name
    assert (best / "training_state/training_step.json").is_file()
    assert any((tmp_path / "run/tensorboard").iterdir())
    assert training.plot_losses(result).axes


def test_resume_continues_at_the_saved_step_with_the_same_total(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", steps=6, eval_every=2)
    first = training.train(training.replace(config, max_steps_this_run=3))
    assert (first.final_step, first.stop_reason) == (3, "paused")
    assert (tmp_path / "run/checkpoints/last").resolve().name == "000003"
    seen = []
    second = training.train(config, on_step=lambda step, loss: seen.append(step))
    assert seen == [4, 5, 6] and second.final_step == 6 and second.stop_reason == "finished"
    assert [step for step, _ in second.val_losses] == [2, 4, 6]


def test_a_killed_run_resumes_from_its_last_checkpoint_with_the_same_total(dataset_root, tmp_path):
    run_dir = tmp_path / "run"
    argv = ["--dataset-root", str(dataset_root), "--output-dir", str(run_dir), "--scale", "smoke",
            "--features", *FEATURES, "--steps", "30", "--eval-every", "5", "--patience", "1000",
            "--threads", "1", "--device", "cpu"]
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    trainer = subprocess.Popen([sys.executable, "-m", "course_lib.train", *argv], env=environment,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = run_dir / "checkpoints" / "last"
    deadline = time.monotonic() + 240
    while not (last.exists() and int(last.resolve().name) >= 10) and time.monotonic() < deadline:
        time.sleep(0.05)
    trainer.send_signal(signal.SIGKILL)
    trainer.wait()
    killed_at = int(last.resolve().name)
    assert 10 <= killed_at < 30, "the run must be killed part way"
    seen = []
    resumed = training.train(training.parse_args(argv), on_step=lambda step, loss: seen.append(step))
    assert seen == list(range(killed_at + 1, 31))
    assert resumed.final_step == 30 and resumed.stop_reason == "finished"
    assert [step for step, _ in resumed.val_losses] == list(range(5, 31, 5))


def test_resume_with_another_config_names_the_differing_fields(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", max_steps_this_run=2)
    training.train(config)
    with pytest.raises(ValueError, match=r"batch_size: saved 2, now 3; lr: saved 0\.0001, now 0\.001"):
        training.train(training.replace(config, lr=1e-3, batch_size=3))


def test_resume_may_change_inference_options_and_reads_an_older_config(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", max_steps_this_run=2)
    training.train(config)
    saved_path = config.output_dir / training.COURSE_CONFIG_FILE
    older = json.loads(saved_path.read_text())
    del older["image_transforms"]  # a run saved before the course had this field
    saved_path.write_text(json.dumps(older))
    options = {**config.policy_options, "n_action_steps": 1}
    resumed = training.train(training.replace(config, policy_options=options, max_steps_this_run=None))
    assert resumed.final_step == config.steps
    with pytest.raises(ValueError, match="image_transforms: saved False, now True"):
        training.train(training.replace(config, image_transforms=True))


def test_the_command_line_turns_image_transforms_on(tmp_path):
    argv = ["--dataset-root", str(tmp_path / "data"), "--output-dir", str(tmp_path / "run")]
    assert not training.parse_args(argv).image_transforms
    assert training.parse_args([*argv, "--image-transforms"]).image_transforms


def test_image_transforms_jitter_each_training_frame_as_lerobot_train_does(dataset_root, tmp_path):
    def front_frames(run: training.Run) -> list[torch.Tensor]:
        return [run.train_set[0]["observation.images.front"] for _ in range(5)]

    plain, augmented = (training.Run(tiny(dataset_root, tmp_path / name, image_transforms=on))
                        for name, on in (("plain", False), ("augmented", True)))
    try:
        assert augmented.lerobot_config.dataset.image_transforms.enable  # saved in the LeRobot config too
        first, *again = front_frames(plain)
        assert all(torch.equal(first, frame) for frame in again)
        first, *again = front_frames(augmented)
        assert not all(torch.equal(first, frame) for frame in again)
    finally:
        plain.close()
        augmented.close()


def test_a_feature_missing_from_the_dataset_is_a_clear_error(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", features=("observation.state", "observation.images.top"))
    with pytest.raises(ValueError, match=r"observation\.images\.top.*does not have.*observation\.images\.front"):
        training.train(config)


def test_an_empty_validation_split_is_a_clear_error(dataset_root, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset_root, root)
    save_split(Split(train=list(range(6)), val=[], val_fraction=0.1, seed=0), split_path(load_local_dataset(root)))
    with pytest.raises(ValueError, match="validation split .* has no episodes"):
        training.train(tiny(root, tmp_path / "run"))
    with pytest.raises(ValueError, match="min_val_frames"):
        save_split(Split(train=[0, 1, 2, 3, 4], val=[5], val_fraction=0.1, seed=0), split_path(load_local_dataset(root)))
        training.train(tiny(root, tmp_path / "run2", min_val_frames=100))


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(dataset_root, tmp_path, monkeypatch):
    from lerobot.scripts import lerobot_train

    real_update = lerobot_train.update_policy

    def update_that_breaks_at_step_3(tracker, policy, batch, *args, **kwargs):
        tracker, outputs = real_update(tracker, policy, batch, *args, **kwargs)
        if tracker.steps >= 2:  # the third call: steps counts finished steps
            tracker.loss = math.nan
        return tracker, outputs

    monkeypatch.setattr(lerobot_train, "update_policy", update_that_breaks_at_step_3)
    result = training.train(tiny(dataset_root, tmp_path / "run"))
    assert result.stop_reason == "nan_loss" and "NaN" in result.message
    assert (tmp_path / "run/checkpoints/last").resolve().name == "000002"
    assert result.best_checkpoint is not None


def test_sanity_run_reports_finite_gradients_and_data_time(dataset_root, tmp_path):
    report = training.sanity_run(tiny(dataset_root, tmp_path / "run"), steps=3)
    assert report.gradients_finite and 0 <= report.data_wait_fraction < 1 and report.steps_per_s > 0
    assert not (tmp_path / "run.sanity").exists()


def test_cli_runs_under_accelerate_launch_on_cpu(dataset_root, tmp_path):
    launcher = Path(sys.executable).parent / "accelerate"
    command = [str(launcher), "launch", "--num_processes", "1", "--cpu", "-m", "course_lib.train",
               "--dataset-root", str(dataset_root), "--output-dir", str(tmp_path / "run"), "--scale", "smoke",
               "--features", *FEATURES, "--steps", "2", "--eval-every", "2", "--threads", "1"]
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "final_step=2" in done.stdout
    assert (tmp_path / "run/checkpoints/best/pretrained_model/model.safetensors").is_file()
    saved = json.loads((tmp_path / "run" / training.COURSE_CONFIG_FILE).read_text())
    assert saved["steps"] == 2 and torch.get_num_threads() >= 1


def test_environment_state_is_normalised_like_the_joint_state(dataset_root, tmp_path):
    policy_config = training.policy_config_for(tiny(dataset_root, tmp_path / "run"), "cpu")
    mapping = policy_config.normalization_mapping
    from lerobot.configs import NormalizationMode

    assert mapping["ENV"] == mapping["STATE"] == NormalizationMode.MEAN_STD


def test_an_input_that_never_changes_is_refused(tmp_path):
    from lerobot.datasets import LeRobotDataset

    names = ["target_cube.x", "target_cube.qx"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "observation.environment_state": {"dtype": "float32", "shape": (2,), "names": names},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
    }
    dataset = LeRobotDataset.create("course/constant", fps=30, features=features, root=tmp_path / "d",
                                    use_videos=False)
    for episode in range(2):
        for t in range(5):
            moving = np.array([t + episode, -t], dtype=np.float32)
            cube = np.array([0.1 * t + episode, 0.0], dtype=np.float32)  # qx stays 0
            dataset.add_frame({"observation.state": moving, "action": moving, "task": "hold still",
                               "observation.environment_state": cube})
        dataset.save_episode()
    dataset.finalize()
    config = tiny(tmp_path / "d", tmp_path / "run", features=training.PRIVILEGED_FEATURES)
    policy_config = training.policy_config_for(config, "cpu")
    training.select_input_features(policy_config, dataset, config.features)
    with pytest.raises(ValueError, match=r"observation\.environment_state.*never change.*\['target_cube\.qx'\]"):
        training.check_inputs_vary(policy_config, dataset)


def test_a_backbone_trained_from_scratch_gets_the_full_learning_rate(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", lr=3e-4)
    assert training.policy_config_for(config, "cpu").optimizer_lr_backbone == 3e-4


def test_a_split_of_other_episodes_is_refused(dataset_root, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset_root, root)
    save_split(Split(train=[0, 1, 2], val=[3], val_fraction=0.1, seed=0), split_path(load_local_dataset(root)))
    with pytest.raises(ValueError, match="covers 4 episodes, but the dataset has 6"):
        training.train(tiny(root, tmp_path / "run"))


def test_a_run_that_reaches_its_last_step_has_finished_even_when_patience_runs_out(dataset_root, tmp_path,
                                                                                   monkeypatch):
    losses = iter([1.0, 2.0, 3.0])
    monkeypatch.setattr(training_loop, "validation_loss", lambda *args, **kwargs: next(losses))
    result = training.train(tiny(dataset_root, tmp_path / "run", patience=1))  # evaluations at steps 2, 4
    assert (result.stop_reason, result.final_step) == ("finished", 4)
    assert training.train(tiny(dataset_root, tmp_path / "run", patience=1)).stop_reason == "finished"  # rerun
    losses = iter([1.0, 2.0, 3.0])
    stopped = training.train(tiny(dataset_root, tmp_path / "run6", patience=1, steps=6))
    assert (stopped.stop_reason, stopped.final_step) == ("early_stopping", 4) and "best at step 2" in stopped.message


def test_a_workspace_copied_to_another_path_resumes(dataset_root, tmp_path):
    workspace = tmp_path / "teacher"
    shutil.copytree(dataset_root, workspace / "datasets" / "pick")
    training.train(tiny(workspace / "datasets" / "pick", workspace / "run", max_steps_this_run=2))
    learner = tmp_path / "learner"
    shutil.copytree(workspace, learner, symlinks=True)
    shutil.rmtree(workspace)
    seen = []
    result = training.train(tiny(learner / "datasets" / "pick", learner / "run"),
                            on_step=lambda step, loss: seen.append(step))
    assert seen == [3, 4] and result.stop_reason == "finished"


def test_a_misspelt_policy_option_names_the_close_matches(dataset_root, tmp_path):
    config = tiny(dataset_root, tmp_path / "run", policy_options={"dim_modle": 64})
    with pytest.raises(ValueError, match=r"Unknown act policy option 'dim_modle' \(did you mean 'dim_model'"):
        training.policy_config_for(config, "cpu")


def test_a_state_only_policy_decodes_no_camera_video(dataset_root, tmp_path):
    def first_sample(features):
        config = tiny(dataset_root, tmp_path / "run", features=features)
        policy_config = training.policy_config_for(config, "cpu")
        full = load_local_dataset(dataset_root)
        training.select_input_features(policy_config, full, config.features)
        skip = training.unread_videos(policy_config, full)
        return training.episode_dataset(config, [0], {}, skip)[0]

    assert not [key for key in first_sample(("observation.state",)) if key.startswith("observation.images")]
    camera_sample = first_sample(("observation.state", "observation.images.front"))
    assert "observation.images.front" in camera_sample and "observation.images.wrist" not in camera_sample


def test_only_a_jump_above_the_recent_gradient_norms_is_a_spike():
    recent = deque(maxlen=training.GRAD_NORM_WINDOW)
    for norm in np.geomspace(500, 15, 100):  # ACT from scratch: huge at first, then steadily 10-25
        assert training.gradient_spike(float(norm), recent) is None
        recent.append(float(norm))
    assert training.gradient_spike(25.0, recent) is None
    assert training.gradient_spike(2000.0, recent) == pytest.approx(float(np.median(recent)))


def test_cli_errors_are_one_line_and_exit_2(dataset_root, tmp_path, capsys):
    argv = ["--dataset-root", str(dataset_root), "--output-dir", str(tmp_path / "run"), "--scale", "smoke",
            "--policy-options", '{"chunk_sise": 5}']
    assert training.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: Unknown act policy option 'chunk_sise' (did you mean 'chunk_size'")
    assert "Traceback" not in err and "--traceback" in err
    with pytest.raises(ValueError, match="chunk_sise"):
        training.main([*argv, "--traceback"])
    with pytest.raises(SystemExit):
        training.main([*argv[:-1], "{dim_model: 64}"])
    assert "is not valid JSON" in capsys.readouterr().err


def test_a_learning_rate_that_is_not_positive_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="lr must be a positive learning rate, got 0"):
        training.preset("smoke", "act", tmp_path / "data", tmp_path / "run", lr=0.0)
