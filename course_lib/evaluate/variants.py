"""Policies side by side, variant by variant: the table and chart of a suite whose scenes each change one thing.

A suite's overall rate hides what a policy survives: 23/100 on the ``visual`` suite could be every variant at a
quarter, or four of them at zero. So read a suite per variant, each rate with its Wilson interval, and compare
two policies on the same seeds with the paired test (:mod:`course_lib.evaluate.paired`), never by the overlap
of their intervals. The outcomes come from :func:`course_lib.rollout.run_episodes` or from the per-episode files
``python -m course_lib.evaluate ... --episodes-file FILE`` writes (:func:`course_lib.rollout.load_outcomes`).
"""

from __future__ import annotations

from collections.abc import Sequence

from course_lib.evaluate.stats import EvalResult
from course_lib.rollout import summarize

ALL_SCENES = "all"
"""The row of a table (and the group of a chart) that counts every scene of the suite together."""


def by_variant(outcomes: Sequence) -> dict[str, EvalResult]:
    """The success rate of each variant (in the suite's order), then of all scenes together (``ALL_SCENES``)."""
    groups: dict[str, list] = {}
    for outcome in outcomes:
        groups.setdefault(outcome.scene.variant or "unchanged", []).append(outcome)
    groups[ALL_SCENES] = list(outcomes)
    return {name: summarize(group) for name, group in groups.items()}


def variant_table(runs: dict[str, Sequence]) -> list[dict[str, str]]:
    """One row per variant, one column per policy: ``"k/n (low–high %)"``; ready for ``pandas.DataFrame``."""
    results = {policy: by_variant(outcomes) for policy, outcomes in runs.items()}
    variants = list(dict.fromkeys(name for per_policy in results.values() for name in per_policy))
    return [{"variant": variant, **{policy: _cell(per_variant.get(variant)) for policy, per_variant in results.items()}}
            for variant in variants]


def _cell(result: EvalResult | None) -> str:
    if result is None:
        return "-"
    low, high = result.interval
    return f"{sum(result.successes)}/{len(result.successes)} ({100 * low:.0f}–{100 * high:.0f} %)"


def plot_by_variant(runs: dict[str, Sequence], title: str = ""):
    """Grouped bars: each variant's success rate per policy, with its 95 % interval; the last group is all scenes."""
    import matplotlib.pyplot as plt
    import numpy as np

    results = {policy: by_variant(outcomes) for policy, outcomes in runs.items()}
    variants = list(dict.fromkeys(name for per_policy in results.values() for name in per_policy))
    width = 0.8 / len(results)
    fig, ax = plt.subplots(figsize=(1.3 * len(variants) + 2, 3.6))
    for index, (policy, per_variant) in enumerate(results.items()):
        positions = np.arange(len(variants)) + (index - (len(results) - 1) / 2) * width
        rates, errors = _rates_and_errors([per_variant.get(variant) for variant in variants])
        ax.bar(positions, rates, width, yerr=errors, capsize=3, label=policy, alpha=0.8)
    ax.set_xticks(np.arange(len(variants)), [name.replace("_", "\n") for name in variants], fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success, % (bars: 95 % Wilson)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    plt.close(fig)  # shown once, as the cell's value
    return fig


def _rates_and_errors(results: list[EvalResult | None]) -> tuple[list[float], list[list[float]]]:
    rates, below, above = [], [], []
    for result in results:
        rate = 0.0 if result is None else 100 * result.success_rate
        low, high = (rate / 100, rate / 100) if result is None else result.interval
        rates.append(rate)
        below.append(rate - 100 * low)
        above.append(100 * high - rate)
    return rates, [below, above]
