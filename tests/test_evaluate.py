"""Success-rate arithmetic and one end-to-end simulated episode of a tiny checkpoint."""

import mediapy
import numpy as np
import pytest
from dataset_fixtures import make_synthetic_dataset

from course_lib import evaluate as evaluation
from course_lib import train as training
from course_lib.evaluate import EvalResult, episode_frames, evaluate, load_policy, plot_success_rates, wilson_interval


@pytest.mark.parametrize(
    ("successes", "n", "expected"),
    [(8, 10, (0.490, 0.943)), (0, 10, (0.0, 0.278)), (10, 10, (0.722, 1.0)), (50, 100, (0.404, 0.596))],
)
def test_wilson_interval(successes, n, expected):
    low, high = wilson_interval(successes, n)
    assert low == pytest.approx(expected[0], abs=1e-3) and high == pytest.approx(expected[1], abs=1e-3)


def test_wilson_interval_rejects_impossible_counts():
    with pytest.raises(ValueError):
        wilson_interval(3, 0)
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def train_tiny(tmp_path, policy: str):
    """A two-step smoke-scale run of ``policy`` on a small synthetic dataset; returns its run folder."""
    root = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, n_frames=32)
    config = training.preset("smoke", policy, root, tmp_path / "run", steps=2, eval_every=2, device="cpu",
                             features=("observation.state", "observation.images.front"), min_val_frames=10)
    training.train(config)
    return tmp_path / "run"


def test_a_tiny_checkpoint_runs_in_the_simulator(tmp_path):
    train_tiny(tmp_path, "act")
    result = evaluate(tmp_path / "run", n_episodes=1, episode_length=5, n_videos=1, videos_dir=tmp_path / "videos")
    assert len(result.successes) == 1 and result.seeds == [10_000]
    assert result.interval == wilson_interval(sum(result.successes), 1)
    assert result.video_paths == [str(tmp_path / "videos" / "eval_episode_0.mp4")]
    assert mediapy.read_video(result.video_paths[0]).shape[0] == 6  # the reset scene and one frame per step
    frames, _ = episode_frames(tmp_path / "run", episode_length=3)
    assert frames.shape == (4, 240, 320, 3)  # filmed larger than the policy's 96 x 128 camera
    policy, _, _ = load_policy(tmp_path / "run", n_action_steps=1)
    assert policy.config.n_action_steps == 1
    with pytest.raises(ValueError, match="between 1 and the predicted chunk's 10 steps"):
        load_policy(tmp_path / "run", n_action_steps=11)
    policy, _, _ = load_policy(tmp_path / "run", temporal_ensemble=0.01)
    assert (policy.config.temporal_ensemble_coeff, policy.config.n_action_steps) == (0.01, 1)
    assert evaluation.main(["--policy", str(tmp_path / "run"), "--temporal-ensemble", "0.01", "--episodes", "2",
                            "--episode-length", "4"]) == 0  # a new chunk each step, batched over 2 episodes


def test_success_plot_has_one_bar_per_policy_at_its_rate():
    def result(successes: int, n: int) -> EvalResult:
        outcomes = [True] * successes + [False] * (n - successes)
        return EvalResult(outcomes, list(range(n)), successes / n, wilson_interval(successes, n), 1.0)

    fig = plot_success_rates({"camera": result(3, 10), "privileged": result(9, 10)})
    bars = fig.axes[0].patches
    assert [round(bar.get_width()) for bar in bars] == [30, 90]


def fake_checkpoint(folder):
    (folder / "pretrained_model").mkdir(parents=True)
    (folder / "pretrained_model" / "config.json").write_text("{}")
    return folder / "pretrained_model"


def test_a_lerobot_train_run_folder_is_accepted(tmp_path):
    run = tmp_path / "outputs" / "train" / "act_so100"
    model = fake_checkpoint(run / "checkpoints" / "000020")
    (run / "checkpoints" / "last").symlink_to("000020")  # lerobot-train's layout: no best
    assert evaluation.resolve_checkpoint(run).resolve() == model
    best = fake_checkpoint(run / "checkpoints" / "best")
    assert evaluation.resolve_checkpoint(run) == best  # course_lib.train's best comes first


def test_impossible_counts_are_refused_before_the_model_loads(tmp_path, capsys):
    missing = tmp_path / "no_such_run"
    with pytest.raises(ValueError, match="at least 1"):
        evaluate(missing, n_episodes=0)  # not FileNotFoundError: nothing was loaded yet
    with pytest.raises(ValueError, match="0 or more"):
        evaluate(missing, n_episodes=3, n_videos=-1)
    with pytest.raises(ValueError, match="pass videos_dir"):
        evaluate(missing, n_episodes=3, n_videos=1)
    with pytest.raises(SystemExit) as exit_:
        evaluation.main([str(missing), "--episodes", "-5"])
    assert exit_.value.code == 2 and "--episodes: must be at least 1, got -5" in capsys.readouterr().err


def test_a_missing_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
    assert evaluation.main([str(tmp_path / "no_such_run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: No trained policy under") and "Traceback" not in err


def test_the_checkpoint_folder_name_is_lerobots():
    # evaluate.py spells it out to stay import-light; LeRobot's constant is the authority.
    from lerobot.utils.constants import PRETRAINED_MODEL_DIR

    from course_lib import evaluate

    assert evaluate.PRETRAINED_MODEL_DIR == PRETRAINED_MODEL_DIR


def test_a_tiny_diffusion_checkpoint_is_evaluated_like_act(tmp_path, capsys):
    """Diffusion keeps a queue of past observations and samples its actions: the same rollout must run it."""
    run = train_tiny(tmp_path, "diffusion")
    result = evaluate(run, n_episodes=2, episode_length=6)
    assert result.seeds == [10_000, 10_001] and len(result.successes) == 2
    assert evaluation.main(["--policy", str(run), "--episodes", "2", "--episode-length", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-3].startswith("success_rate=") and lines[-1].startswith("ci_high=")


def lerobot_env_for(policy, episode_length: int):
    """LeRobot's own vector env for ``policy``: its cameras at their size, as ``lerobot-eval --env.type=so100_sim``."""
    from lerobot.envs import make_env
    from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES

    from course_lib.envs import SO100SimEnvConfig

    shapes = {name.removeprefix(f"{OBS_IMAGES}."): feature.shape
              for name, feature in policy.config.input_features.items() if name.startswith(OBS_IMAGES)}
    _, height, width = next(iter(shapes.values()))
    config = SO100SimEnvConfig(cameras=tuple(shapes), observation_height=height, observation_width=width,
                               episode_length=episode_length,
                               privileged_state=OBS_ENV_STATE in policy.config.input_features)
    envs = make_env(config, n_envs=1)
    return config, envs, next(iter(next(iter(envs.values())).values()))


def test_lerobots_eval_loop_and_the_course_rollout_take_the_same_actions(tmp_path):
    """The course counts every episode with its own engine (``course_lib.rollout``); LeRobot has another
    (``eval_policy``, behind ``lerobot-eval``). This test is the only place the course still runs LeRobot's.

    On the same checkpoint and seeds they must send the arm the very same actions, bit for bit, and count
    the same successes, or the course's numbers and ``lerobot-eval``'s would drift apart unnoticed.
    """
    import contextlib
    import io

    import torch
    from lerobot.envs import close_envs, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.scripts.lerobot_eval import rollout as lerobot_rollout

    from course_lib.rollout import LeRobotBatchPolicy, run_episodes
    from course_lib.scenes import seeded_scenes

    run = train_tiny(tmp_path, "act")
    policy, preprocessor, postprocessor = load_policy(run)
    env_config, envs, env = lerobot_env_for(policy, episode_length=8)
    processors = (*make_env_pre_post_processors(env_config, policy.config), preprocessor, postprocessor)
    try:
        with torch.no_grad(), contextlib.redirect_stderr(io.StringIO()):  # a progress bar per step
            lerobots = lerobot_rollout(env, policy, *processors,
                                       seeds=[10_000])["action"][0].numpy()
            info = eval_policy(env, policy, *processors, n_episodes=2, start_seed=10_000)
    finally:
        close_envs(envs)

    class Recorded(LeRobotBatchPolicy):
        def act(self, observations, tasks, active):
            actions = super().act(observations, tasks, active)
            sent.append(actions[0])
            return actions

    sent = []
    run_episodes(Recorded(run), seeded_scenes("red", 1), episode_length=8, progress=False)
    assert lerobots.shape == (8, 6) and np.array_equal(np.stack(sent), lerobots)
    ours = evaluate(run, n_episodes=2, episode_length=8)
    assert ours.seeds == [episode["seed"] for episode in info["per_episode"]]
    assert ours.successes == [bool(episode["success"]) for episode in info["per_episode"]]


@pytest.mark.parametrize(("module", "name", "says"), [
    ("course_lib.evaluate", "evaluate_vla", "evaluate(<VLA run>"),
    ("course_lib.evaluate", "per_step_bars_hidden", "course_lib.rollout"),
    ("course_lib.deploy.policies", "VLAChunkPolicy", "load_chunk_policy('vla'"),
])
def test_a_name_removed_with_the_second_engine_says_where_its_job_went(module, name, says):
    import importlib

    with pytest.raises(ImportError, match="was removed") as error:
        exec(f"from {module} import {name}", {})
    assert says in str(error.value)
    assert not hasattr(importlib.import_module(module), "no_such_name")
