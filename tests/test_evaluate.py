"""Success-rate arithmetic and one end-to-end simulated episode of a tiny checkpoint."""

import pytest
from dataset_fixtures import make_synthetic_dataset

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


def test_a_tiny_checkpoint_runs_in_the_simulator(tmp_path):
    root = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, n_frames=32)
    config = training.preset("smoke", "act", root, tmp_path / "run", steps=2, eval_every=2, device="cpu",
                             features=("observation.state", "observation.images.front"), min_val_frames=10)
    training.train(config)
    result = evaluate(tmp_path / "run", n_episodes=1, episode_length=5)
    assert len(result.successes) == 1 and result.seeds == [10_000]
    assert result.interval == wilson_interval(sum(result.successes), 1)
    frames, _ = episode_frames(tmp_path / "run", episode_length=3)
    assert frames.shape[1:] == (96, 128, 3) and len(frames) >= 3
    policy, _, _ = load_policy(tmp_path / "run", n_action_steps=1)
    assert policy.config.n_action_steps == 1
    with pytest.raises(ValueError, match="between 1 and the predicted chunk's 10 steps"):
        load_policy(tmp_path / "run", n_action_steps=11)


def test_success_plot_has_one_bar_per_policy_at_its_rate():
    def result(successes: int, n: int) -> EvalResult:
        outcomes = [True] * successes + [False] * (n - successes)
        return EvalResult(outcomes, list(range(n)), successes / n, wilson_interval(successes, n), 1.0)

    fig = plot_success_rates({"camera": result(3, 10), "privileged": result(9, 10)})
    bars = fig.axes[0].patches
    assert [round(bar.get_width()) for bar in bars] == [30, 90]
