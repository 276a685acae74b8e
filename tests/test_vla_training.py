"""The VLA training pipeline on the synthetic dataset with the tiny architecture (seconds per run)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from course_lib.vla import data as vla_data
from course_lib.vla import train as vla_train
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.checkpoints import CONFIG_FILE, TRAINING_STATE_FILE, check_resumable
from course_lib.vla.data import VLAFrames, action_chunks, load_frames, resize_frames, split_by_episode
from course_lib.vla.plots import plot_vla_losses
from course_lib.vla.policy import VLAPolicy
from course_lib.vla.train import Run, VLATrainConfig, train_vla

TINY_SIZE = BaseModelConfig.tiny().image_size


def tiny_config(output_dir: Path, roots: list[Path], cache_dir: Path, **overrides) -> VLATrainConfig:
    settings = dict(model=BaseModelConfig.tiny(), batch_size=8, steps=30, warmup_steps=3, eval_every=15,
                    lr=3e-3, max_val_frames=48, cache_dir=cache_dir)
    settings.update(overrides)
    regime = settings.pop("regime", "pretrain")
    return VLATrainConfig(output_dir=output_dir, regime=regime, dataset_roots=roots, **settings)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("frame_cache")


@pytest.fixture(scope="module")
def pretrained(good_root: Path, cache_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    config = tiny_config(tmp_path_factory.mktemp("pretrain") / "run", [good_root], cache_dir)
    return config, train_vla(config, progress=False)


def hand_made_frames(episode_lengths: list[int], tasks: list[str]) -> VLAFrames:
    """Frames whose action at global frame i is i (in every joint): easy to check by eye."""
    n = sum(episode_lengths)
    episode = np.repeat(np.arange(len(episode_lengths)), episode_lengths)
    frame = np.concatenate([np.arange(length) for length in episode_lengths])
    values = np.repeat(np.arange(n, dtype=np.float32)[:, None], 6, axis=1)
    return VLAFrames(images=np.zeros((n, 4, 4, 3), np.uint8), states=values.copy(), actions=values,
                     episode=episode, frame=frame, tasks=tasks)


# ── Frames ──────────────────────────────────────────────────────────────────────────────────


def test_load_frames_stacks_datasets_and_reuses_the_cache(good_root, tmp_path, monkeypatch):
    frames = load_frames([good_root, good_root], TINY_SIZE, cache_dir=tmp_path, progress=False)
    assert frames.images.shape == (2 * 216, TINY_SIZE, TINY_SIZE, 3) and frames.images.dtype == np.uint8
    assert frames.states.shape == frames.actions.shape == (2 * 216, 6)
    assert frames.n_episodes == 12 and frames.episode.max() == 11  # the second dataset's ids follow the first's
    assert frames.instructions(np.array([0])) == ["pick the red cube and place it in the bin"]

    def no_decoding(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(vla_data, "decode_dataset", no_decoding)
    again = load_frames([good_root], TINY_SIZE, cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(again.images, frames.images[:216])


def test_cache_key_changes_when_the_dataset_grows(good_root, tmp_path):
    import shutil

    copy = shutil.copytree(good_root, tmp_path / "dataset")
    before = vla_data.dataset_identity(copy, TINY_SIZE, "front")
    info = copy / "meta/info.json"
    info.write_text(info.read_text().replace('"total_episodes": 6', '"total_episodes": 7'))
    assert vla_data.dataset_identity(copy, TINY_SIZE, "front") != before


def test_a_missing_camera_is_named_with_the_fix(good_root):
    with pytest.raises(ValueError, match=r"no camera 'top'.*\['front', 'wrist'\]"):
        load_frames([good_root], TINY_SIZE, camera="top", progress=False)


def test_resize_frames_is_deterministic_and_square():
    images = np.random.default_rng(0).integers(0, 256, (3, 96, 128, 3), dtype=np.uint8)
    resized = resize_frames(images, 32)
    assert resized.shape == (3, 32, 32, 3) and resized.dtype == np.uint8
    np.testing.assert_array_equal(resized, resize_frames(images, 32))


def test_action_chunks_repeat_the_last_action_of_each_episode():
    frames = hand_made_frames([3, 2], ["a", "a"])
    chunks = action_chunks(frames, 4)[..., 0]
    np.testing.assert_array_equal(chunks, [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2], [3, 4, 4, 4], [4, 4, 4, 4]])


def test_split_keeps_episodes_whole_and_puts_every_task_in_validation():
    tasks = ["red"] * 4 + ["blue"] * 3 + ["green"]
    frames = hand_made_frames([5] * len(tasks), tasks)
    train_idx, val_idx = split_by_episode(frames, val_fraction=0.1, seed=0)
    train_episodes, val_episodes = set(frames.episode[train_idx]), set(frames.episode[val_idx])
    assert not train_episodes & val_episodes
    assert len(train_idx) + len(val_idx) == len(frames)
    assert {tasks[e] for e in val_episodes} == {"red", "blue"}  # green has one episode: training only
    assert 7 in train_episodes


# ── Training ────────────────────────────────────────────────────────────────────────────────


def test_pretraining_lowers_the_loss_and_keeps_best_and_last(pretrained):
    config, result = pretrained
    losses = [loss for _, loss in result.train_losses]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    assert result.stop_reason == "finished" and result.final_step == 30
    assert [step for step, _ in result.val_losses] == [15, 30]
    assert all(np.isfinite(error) and error >= 0 for _, error in result.val_l1_deg)
    assert result.trainable_params == result.total_params > 0
    for name in ("best", "last"):
        assert (config.output_dir / name / "model.safetensors").is_file()
        assert (config.output_dir / name / "action_tokenizer.json").is_file()


def test_lora_trains_only_the_adapters(pretrained, good_root, cache_dir, tmp_path):
    base_config, _ = pretrained
    config = tiny_config(tmp_path / "lora", [good_root], cache_dir, regime="lora", base_dir=base_config.output_dir)
    run = Run(config, progress=False)
    before = {name: value.detach().clone() for name, value in run.model.named_parameters()}
    for _ in range(3):
        run.train_step()
    after = dict(run.model.named_parameters())
    adapters = [name for name in before if "lora_" in name]
    assert adapters
    for name, value in before.items():
        if "lora_" not in name:
            assert torch.equal(value, after[name]), f"base weight {name} changed"
    assert any(not torch.equal(before[name], after[name]) for name in adapters)


def test_lora_run_saves_an_adapter_with_the_base_tokenizers(pretrained, good_root, cache_dir, tmp_path):
    base_config, _ = pretrained
    config = tiny_config(tmp_path / "lora", [good_root], cache_dir, regime="lora", base_dir=base_config.output_dir,
                         steps=6, eval_every=3)
    result = train_vla(config, progress=False)
    assert result.trainable_params < result.total_params
    best = config.output_dir / "best"
    assert (best / "adapter_model.safetensors").is_file() and not (best / "model.safetensors").exists()
    assert (best / "action_tokenizer.json").read_text() == (
        base_config.output_dir / "best" / "action_tokenizer.json").read_text()


def test_a_lora_run_finds_its_base_after_the_checkout_moves(pretrained, good_root, cache_dir, tmp_path):
    import shutil

    from course_lib.vla.policy import VLAPolicy

    base_config, _ = pretrained
    checkout = tmp_path / "checkout"
    shutil.copytree(base_config.output_dir / "best", checkout / "data" / "base")
    config = tiny_config(checkout / "runs" / "lora", [good_root], cache_dir, regime="lora",
                         base_dir=checkout / "data" / "base", steps=2, eval_every=2)
    train_vla(config, progress=False)
    checkout.rename(tmp_path / "moved")
    policy = VLAPolicy.from_folder(tmp_path / "moved" / "runs" / "lora")
    assert policy.chunk_size == config.chunk_size


def test_full_fine_tuning_trains_everything_with_the_base_tokenizers(pretrained, good_root, cache_dir, tmp_path):
    base_config, _ = pretrained
    config = tiny_config(tmp_path / "full", [good_root], cache_dir, regime="full", base_dir=base_config.output_dir,
                         steps=2, eval_every=2)
    result = train_vla(config, progress=False)
    assert result.trainable_params == result.total_params
    assert (config.output_dir / "best" / "state_tokenizer.json").read_text() == (
        base_config.output_dir / "best" / "state_tokenizer.json").read_text()


def test_a_time_budget_stops_with_a_checkpoint_and_a_rerun_continues(good_root, cache_dir, tmp_path):
    config = tiny_config(tmp_path / "run", [good_root], cache_dir, steps=4, max_minutes=1e-9)
    first = train_vla(config, progress=False)
    assert (first.stop_reason, first.final_step, first.best_step) == ("time_budget", 1, 1)
    second = train_vla(replace(config, max_minutes=None), progress=False)
    assert (second.stop_reason, second.final_step) == ("finished", 4)


def test_resume_continues_from_the_saved_step_with_the_optimizer(good_root, cache_dir, tmp_path, monkeypatch):
    config = tiny_config(tmp_path / "run", [good_root], cache_dir, steps=20, eval_every=10)
    original_step = Run.train_step

    def interrupted_at_15(run: Run) -> float:
        if run.step == 15:
            raise KeyboardInterrupt
        return original_step(run)

    monkeypatch.setattr(Run, "train_step", interrupted_at_15)
    with pytest.raises(KeyboardInterrupt):
        train_vla(config, progress=False)
    monkeypatch.setattr(Run, "train_step", original_step)

    saved = torch.load(config.output_dir / "last" / TRAINING_STATE_FILE, weights_only=True)
    run = Run(config, progress=False)
    assert run.step == 10
    restored = run.optimizer.state_dict()["state"]
    assert int(restored[0]["step"]) == 10
    torch.testing.assert_close(restored[0]["exp_avg"], saved["optimizer"]["state"][0]["exp_avg"])

    result = train_vla(config, progress=False)
    assert result.final_step == 20
    assert [step for step, _ in result.train_losses] == list(range(1, 21))


def test_a_different_config_is_refused(pretrained):
    config, _ = pretrained
    with pytest.raises(ValueError, match=r"lr differ.*Pick a new --output-dir"):
        train_vla(replace(config, lr=config.lr / 2), progress=False)


def test_a_setting_an_older_run_did_not_save_takes_its_default(pretrained, tmp_path):
    config, _ = pretrained
    older = replace(config, output_dir=tmp_path / "older")
    older.output_dir.mkdir()
    saved = older.to_json()
    del saved["question_weight"], saved["model"]["resnet_stride"]  # as if saved before the settings existed
    (older.output_dir / CONFIG_FILE).write_text(json.dumps(saved))
    check_resumable(older)  # this run uses the default, so it learns what the older one did
    with pytest.raises(ValueError, match="question_weight differ"):
        check_resumable(replace(older, question_weight=older.question_weight / 2))


def test_nan_loss_stops_and_names_the_learning_rate(good_root, cache_dir, tmp_path):
    config = tiny_config(tmp_path / "run", [good_root], cache_dir, lr=float("inf"))
    result = train_vla(config, progress=False)
    assert result.stop_reason == "nan_loss"
    assert "Lower the learning rate" in result.message


def test_fine_tuning_without_a_base_names_the_option(good_root, tmp_path, capsys):
    code = vla_train.main(["--regime", "lora", "--datasets", str(good_root), "--output-dir", str(tmp_path / "x"),
                           "--steps", "5"])
    assert code == 2
    assert "--base-dir" in capsys.readouterr().err


def test_the_command_line_builds_the_config(good_root, tmp_path):
    config = vla_train.parse_args(["--regime", "lora", "--datasets", str(good_root), str(good_root), "--output-dir",
                                   str(tmp_path), "--base-dir", str(tmp_path), "--tiny", "--lora-r", "4",
                                   "--no-augment", "--max-minutes", "2.5"])
    assert (config.regime, config.lora.r, config.augment, config.max_minutes) == ("lora", 4, False, 2.5)
    assert config.dataset_roots == [good_root, good_root] and config.model == BaseModelConfig.tiny()


def test_plot_marks_the_best_step_of_each_run(pretrained):
    import matplotlib

    matplotlib.use("Agg")
    _, result = pretrained
    figure = plot_vla_losses({"base": result})
    labels = [line.get_label() for line in figure.axes[0].get_lines()]
    assert "base (validation)" in labels
    best = [line for line in figure.axes[0].get_lines() if line.get_marker() == "*"]
    assert best[0].get_xdata()[0] == result.best_step


# ── Rollout policy ──────────────────────────────────────────────────────────────────────────


def observations(n_envs: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"front": rng.integers(0, 256, (n_envs, 96, 128, 3), dtype=np.uint8),
            "state": rng.normal(0, 10, (n_envs, 6)).astype(np.float32)}


def test_policy_generates_one_batched_chunk_per_n_action_steps(pretrained):
    config, _ = pretrained
    policy = VLAPolicy.from_folder(config.output_dir, n_action_steps=3)
    assert policy.chunk_size == config.chunk_size
    policy.reset(2)
    tasks = ["pick the red cube and place it in the bin", "pick the blue cube and place it in the bin"]
    actions = [policy.act(observations(2), tasks) for _ in range(7)]
    assert all(a.shape == (2, 6) and a.dtype == np.float32 and np.isfinite(a).all() for a in actions)
    assert policy.generation_calls == 3  # steps 1, 4 and 7
    assert policy.chunks_generated == 6


def test_policy_refills_only_the_environments_that_need_it(pretrained):
    config, _ = pretrained
    policy = VLAPolicy.from_folder(config.output_dir, n_action_steps=2)
    policy.reset(3)
    tasks = ["pick the red cube and place it in the bin"] * 3
    policy.act(observations(3), tasks)
    policy.queues[1].clear()  # as if environment 1 had just been reset
    policy.act(observations(3), tasks)
    assert (policy.generation_calls, policy.chunks_generated) == (2, 4)


def test_a_state_outside_the_statistics_is_warned_once_per_episode_and_counted(pretrained, caplog):
    from course_lib.sim.units import MOTOR_NAMES
    from course_lib.vla.policy import JOINT_NAMES

    assert JOINT_NAMES == MOTOR_NAMES
    config, _ = pretrained
    policy = VLAPolicy.from_folder(config.output_dir, n_action_steps=1)
    policy.reset(2)
    seen = observations(2)
    seen["state"] = np.clip(seen["state"], policy.state_tok.low, policy.state_tok.high).astype(np.float32)
    seen["state"][1, 0] = policy.state_tok.high[0] + 90  # a calibration 90 degrees off, on environment 1
    tasks = ["pick the red cube and place it in the bin"] * 2
    with caplog.at_level("WARNING", logger="course_lib.vla.policy"):
        for _ in range(3):
            policy.act(seen, tasks)
    warnings = [r.getMessage() for r in caplog.records if "outside the training statistics" in r.getMessage()]
    assert len(warnings) == 1 and "environment 1" in warnings[0] and "shoulder_pan" in warnings[0]
    assert policy.state_clipped.tolist() == [0, 3]


def test_a_lora_run_whose_base_moved_is_evaluated_with_base_dir(pretrained, good_root, cache_dir, tmp_path, capsys):
    import shutil

    from course_lib.evaluate.command import main

    base_config, _ = pretrained
    base = shutil.copytree(base_config.output_dir / "best", tmp_path / "base")
    config = tiny_config(tmp_path / "lora", [good_root], cache_dir, regime="lora", base_dir=base, steps=2, eval_every=2)
    train_vla(config, progress=False)
    moved = base.rename(tmp_path / "moved_base")
    arguments = [str(config.output_dir), "--episodes", "1", "--episode-length", "2"]
    assert main(arguments) == 2 and "base_dir=" in capsys.readouterr().err
    assert main([*arguments, "--base-dir", str(moved)]) == 0
    assert '"n": 1' in capsys.readouterr().out


def test_lora_policy_merged_or_not_acts_the_same(pretrained, good_root, cache_dir, tmp_path):
    base_config, _ = pretrained
    config = tiny_config(tmp_path / "lora", [good_root], cache_dir, regime="lora", base_dir=base_config.output_dir,
                         steps=4, eval_every=2)
    train_vla(config, progress=False)
    tasks = ["pick the red cube and place it in the bin"]
    actions = []
    for merge in (True, False):
        policy = VLAPolicy.from_folder(config.output_dir, merge=merge)
        policy.reset(1)
        actions.append(policy.act(observations(1), tasks))
    np.testing.assert_allclose(actions[0], actions[1], atol=1e-4)
