"""Does the trained policy actually solve the task, and when it fails, why? One module per idea:

- :mod:`~course_lib.evaluate.success_rate`: a checkpoint's success rate on seeded scenes (and its videos),
  run by :mod:`course_lib.rollout`, whose actions are LeRobot's ``eval_policy``'s bit for bit;
- :mod:`~course_lib.evaluate.stats`: the success rate's 95 % Wilson interval;
- :mod:`~course_lib.evaluate.paired`: two policies on the same seeds, compared (exact McNemar test);
- :mod:`~course_lib.evaluate.failures`: why an episode failed and where the jaws first closed, from the
  simulator's ground truth;
- :mod:`~course_lib.evaluate.checkpoints`: finding and loading a trained policy;
- :mod:`~course_lib.evaluate.offline`: action error on held-out dataset episodes, every frame, against success;
- :mod:`~course_lib.evaluate.latency`: is each control step fast enough for 30 Hz (the worst one too)?
- :mod:`~course_lib.evaluate.outcomes`: judging trials on a real arm: a CSV trial log and its buttons;
- :mod:`~course_lib.evaluate.suites`: the expert and random reference policies, and a suite's policy by name;
- :mod:`~course_lib.evaluate.plots`; :mod:`~course_lib.evaluate.command` (``python -m course_lib.evaluate``).

The seeded scenes and suites every evaluation runs on are :mod:`course_lib.scenes`, below this package,
:mod:`course_lib.rollout` and the VLA study alike.

Everything the course imports from ``course_lib.evaluate`` is re-exported here. Nothing here imports
torch, LeRobot or MuJoCo: ``--help`` must stay instant.
"""

from course_lib.evaluate.checkpoints import (
    CHECKPOINT_LINKS,
    PRETRAINED_MODEL_DIR,
    RUN_FILE,
    is_vla_run,
    load_merged_adapter,
    load_policy,
    resolve_checkpoint,
)
from course_lib.evaluate.command import main
from course_lib.evaluate.failures import (
    FAILURE_MODES,
    Failure,
    FirstClose,
    GroundTruth,
    classify_failure,
    count_failures,
    first_close,
)
from course_lib.evaluate.latency import LatencyReport, measure_latency, plot_latency, sim_observations
from course_lib.evaluate.offline import OfflineError, offline_error, plot_offline_vs_success
from course_lib.evaluate.outcomes import Trial, TrialLog, outcome_widget
from course_lib.evaluate.paired import PairedComparison, mcnemar_exact, paired_comparison
from course_lib.evaluate.plots import plot_failure_modes, plot_first_close, plot_success_rates
from course_lib.evaluate.stats import EvalResult, rate_text, wilson_interval
from course_lib.evaluate.success_rate import check_episode_counts, episode_frames, evaluate, film_episode
from course_lib.scenes import DEFAULT_START_SEED

__all__ = [
    "CHECKPOINT_LINKS", "DEFAULT_START_SEED", "FAILURE_MODES", "PRETRAINED_MODEL_DIR", "RUN_FILE", "EvalResult",
    "Failure", "FirstClose", "GroundTruth", "LatencyReport", "OfflineError", "PairedComparison", "Trial", "TrialLog",
    "check_episode_counts", "classify_failure", "count_failures", "episode_frames", "evaluate", "film_episode",
    "first_close", "is_vla_run", "load_merged_adapter", "load_policy", "main",
    "mcnemar_exact", "measure_latency", "offline_error", "outcome_widget", "paired_comparison",
    "plot_failure_modes", "plot_first_close", "plot_latency", "plot_offline_vs_success",
    "plot_success_rates",
    "resolve_checkpoint", "sim_observations", "rate_text", "wilson_interval",
]


MOVED = {
    "evaluate_vla": "evaluate() now runs a course VLA too: call evaluate(<VLA run>, ...)",
    "env_config_for": "the course no longer builds LeRobot envs to evaluate; course_lib.rollout runs every episode "
                      "(tests/test_evaluate.py shows LeRobot's env for a policy)",
    "first_episode_camera": "videos come from course_lib.rollout.episode_video (no auto-reset to work around)",
    "per_step_bars_hidden": "course_lib.rollout draws one bar per evaluation, not one per step: nothing to hide",
}
"""Names this package exported before it had one rollout engine, and where their job is done now."""


def __getattr__(name: str):
    if name in MOVED:  # ImportError, not AttributeError: `from ... import` would replace an AttributeError's words
        raise ImportError(f"course_lib.evaluate.{name} was removed: {MOVED[name]}")
    raise AttributeError(f"module 'course_lib.evaluate' has no attribute {name!r}")
