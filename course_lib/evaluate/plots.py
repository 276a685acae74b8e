"""Success rates side by side, each with its interval; why each policy failed, mode by mode; where the jaws closed."""

from __future__ import annotations

from collections.abc import Sequence

from course_lib.evaluate.stats import EvalResult


def plot_success_rates(results: dict[str, EvalResult]):
    """One bar per policy, with its 95 % interval: overlapping intervals mean "not shown to differ"."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 0.6 + 0.6 * len(results)))
    names = list(results)
    rates = [100 * results[name].success_rate for name in names]
    lows = [rate - 100 * results[name].interval[0] for name, rate in zip(names, rates)]
    highs = [100 * results[name].interval[1] - rate for name, rate in zip(names, rates)]
    ax.barh(names, rates, xerr=[lows, highs], capsize=4, color="tab:blue", alpha=0.7)
    for row, name in enumerate(names):
        ax.text(1, row, f"{sum(results[name].successes)}/{len(results[name].successes)}", va="center")
    ax.set_xlim(0, 100)
    ax.set_xlabel("success rate, % (bars: 95 % Wilson interval)")
    ax.invert_yaxis()
    fig.tight_layout()
    plt.close(fig)  # shown once, as the cell's value
    return fig


def plot_failure_modes(counts: dict[str, dict[str, int]]):
    """Why each policy failed: one stacked horizontal bar per policy, one segment per failure mode.

    ``counts`` maps a policy's name to its counts per mode (``count_failures`` or
    ``TrialLog.failure_counts``). Modes no policy shows are left out of the legend; a policy that never
    failed gets an empty bar.
    """
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from course_lib.evaluate.failures import FAILURE_MODES

    if not counts:
        raise ValueError("nothing to plot: pass at least one {policy: {failure mode: count}}")
    extra = sorted({mode for per_mode in counts.values() for mode in per_mode} - set(FAILURE_MODES))
    if extra:
        raise ValueError(f"unknown failure modes {extra}; the modes are {', '.join(FAILURE_MODES)}")
    modes = [mode for mode in FAILURE_MODES if any(per_mode.get(mode, 0) for per_mode in counts.values())]
    names = list(counts)
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.6 * len(names)))
    colors = plt.get_cmap("tab10")
    left = [0] * len(names)
    for mode in modes:
        widths = [counts[name].get(mode, 0) for name in names]
        ax.barh(names, widths, left=left, color=colors(FAILURE_MODES.index(mode)), label=mode.replace("_", " "))
        left = [start + width for start, width in zip(left, widths)]
    for row, total in enumerate(left):
        ax.text(total + 0.05 * max(max(left), 1), row, f"{total} failed" if total else "no failures", va="center")
    ax.set_xlim(0, 1.25 * max(max(left), 1))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # counts of episodes
    ax.set_xlabel("failed episodes, by the first thing that went wrong")
    ax.invert_yaxis()
    if modes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, title="failure mode")
    fig.tight_layout()
    plt.close(fig)  # shown once, as the cell's value
    return fig


def plot_first_close(outcomes: Sequence, control_hz: float = 30.0, title: str = ""):
    """When and where the jaws first closed in each episode, coloured by how the episode ended.

    ``outcomes`` are ``course_lib.rollout.EpisodeOutcome``s. Left: the grasp point's height above the cube's
    centre; right: its distance from the centre across the table; both against the time of closing. Below
    the dashed lines closing can pinch the cube. Failures that close at the same moment as one another, but
    above the lines, close on a schedule instead of on what the camera shows.
    """
    import matplotlib.pyplot as plt

    from course_lib.evaluate.failures import FAILURE_MODES, GRASP_HEIGHT_TOLERANCE, GRASP_XY_TOLERANCE

    closed = [outcome for outcome in outcomes if outcome.first_close is not None]
    colors = plt.get_cmap("tab10")
    groups = {"success": [o for o in closed if o.success]}
    groups |= {mode: [o for o in closed if o.failure_mode == mode] for mode in FAILURE_MODES}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharex=True)
    panels = ((axes[0], "height", GRASP_HEIGHT_TOLERANCE, "grasp point above the cube centre (cm)"),
              (axes[1], "distance", GRASP_XY_TOLERANCE, "grasp point to cube centre, across (cm)"))
    for ax, field, tolerance, label in panels:
        ax.axhline(100 * tolerance, color="grey", linestyle="--", linewidth=1)
        for name, group in groups.items():
            if group:
                # the failure modes take the colours plot_failure_modes gives them
                color = "black" if name == "success" else colors(FAILURE_MODES.index(name))
                ax.scatter([o.first_close.step / control_hz for o in group],
                           [100 * getattr(o.first_close, field) for o in group], s=14, color=color,
                           marker="o" if name == "success" else "x", label=f"{name.replace('_', ' ')} ({len(group)})")
        ax.set_xlabel("time the jaws first closed (s)")
        ax.set_ylabel(label)
        if not closed:
            ax.text(0.5, 0.5, f"the jaws never closed\nin these {len(outcomes)} episodes", transform=ax.transAxes,
                    ha="center", va="center")
    if closed:
        axes[1].legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, title="episode")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    plt.close(fig)  # shown once, as the cell's value
    return fig
