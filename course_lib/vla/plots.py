"""Figures for notebook 04b: action tokens on a trajectory, memory per precision, training curves."""

from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np

from course_lib.vla.action_tokenizer import ActionTokenizer

if TYPE_CHECKING:
    from course_lib.vla.train import VLATrainResult

JOINT_LABELS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def round_trip_error(action_tok: ActionTokenizer, actions: np.ndarray) -> np.ndarray:
    """``|decode(encode(a)) − a|`` per value (LeRobot units): what 256 bins cost in precision."""
    before = action_tok.clipped_count
    error = np.abs(action_tok.decode(action_tok.encode(actions)) - actions)
    action_tok.clipped_count = before  # a demonstration, not a deployment: leave the counter as it was
    return error


def minmax_bins(batch: np.ndarray, n_bins: int = 256) -> np.ndarray:
    """The tutorial's binning: normalised by *this batch's* min and max. Shown to be wrong, not used.

    The same joint angle lands in different bins depending on what else is in the batch, so the model
    is taught inconsistent targets, and at inference (a batch of one) there is no min/max to undo.
    """
    low, high = batch.min(axis=0), batch.max(axis=0)
    scaled = 2 * (batch - low) / np.maximum(high - low, 1e-8) - 1
    return np.digitize(scaled, np.linspace(-1, 1, n_bins)) - 1  # OpenVLA's edges, on the wrong statistics


def plot_tokenization(action_tok: ActionTokenizer, episode_actions: np.ndarray, joint: int = 0):
    """Left: one joint's trajectory and its decoded tokens; right: the round-trip error per joint."""
    import matplotlib.pyplot as plt

    decoded = action_tok.decode(action_tok.encode(episode_actions))
    errors = round_trip_error(action_tok, episode_actions)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.4))
    left.plot(episode_actions[:, joint], label="recorded action", lw=2)
    left.step(range(len(decoded)), decoded[:, joint], where="mid", label="decoded token (bin centre)", lw=1)
    left.set_xlabel("frame")
    left.set_ylabel(f"{JOINT_LABELS[joint]} target")
    left.set_title(f"{JOINT_LABELS[joint]}: bin width {action_tok.bin_width[joint]:.2f}")
    left.legend(fontsize=8)
    right.bar(JOINT_LABELS, errors.max(axis=0), label="max error, this episode")
    right.plot(JOINT_LABELS, action_tok.bin_width / 2, "k_", markersize=20, label="half a bin")
    right.set_ylabel("|decoded − recorded| (deg, gripper %)")
    right.tick_params(axis="x", rotation=30)
    right.legend(fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


def plot_memory(table: dict[str, float]):
    """Weight memory of the same model at each precision (MiB)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2.6))
    names = list(table)
    ax.barh(names, [table[n] for n in names], color=["tab:gray", "tab:blue", "tab:green"][: len(names)])
    for row, name in enumerate(names):
        ax.text(table[name], row, f" {table[name]:.1f} MiB", va="center")
    ax.set_xlabel("model footprint, MiB")
    ax.set_xlim(0, 1.3 * max(table.values()))
    ax.invert_yaxis()
    fig.tight_layout()
    plt.close(fig)
    return fig


def plot_vla_losses(results: dict[str, VLATrainResult]):
    """Train (faint) and validation (dots) loss of several runs on one axis, each best step marked."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(8, 4.5))
    for (name, result), color in zip(results.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 10):
        if result.train_losses:
            steps, losses = zip(*result.train_losses)
            axes.plot(steps, losses, color=color, alpha=0.3)
        if result.val_losses:
            steps, losses = zip(*result.val_losses)
            axes.plot(steps, losses, "o-", color=color, label=f"{name} (validation)")
        if result.best_step is not None:
            axes.plot([result.best_step], [result.best_val_loss], "*", color=color, markersize=14)
    axes.set(xlabel="step", ylabel="action-token cross-entropy", yscale="log",
             title="VLA training: train (faint), validation (dots), best kept step (star)")
    axes.legend()
    figure.tight_layout()
    return figure


def plot_renders(renders, answers_xy: np.ndarray | None = None, n: int = 8):
    """The VLM stage's scenes with what the simulator knows of them: each cube's true position written as
    ``colour (x, y)`` below its image; with ``answers_xy`` (n, 5, 2, as returned per colour), the model's
    answer beside it and the error in millimetres."""
    import matplotlib.pyplot as plt

    from course_lib.vla.base import COLOURS

    n = min(n, len(renders))
    columns = min(n, 4)
    rows = -(-n // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.0 * rows), squeeze=False)
    for index, axis in enumerate(axes.flat):
        axis.axis("off")
        if index >= n:
            continue
        axis.imshow(renders.images[index])
        lines = []
        for colour_index in np.flatnonzero(np.isfinite(renders.cube_xy[index, :, 0])):
            truth = renders.cube_xy[index, colour_index]
            line = f"{COLOURS[colour_index]} ({truth[0]:+.2f}, {truth[1]:+.2f})"
            if renders.in_bin[index, colour_index]:
                line += " in bin"
            if answers_xy is not None:
                guess = answers_xy[index, colour_index]
                line += f" → {1000 * np.linalg.norm(guess - truth):.0f} mm off"
            lines.append(line)
        lines.append("gripper " + ("open" if renders.gripper_open[index] else "shut"))
        axis.set_title("\n".join(lines), fontsize=7)
    figure.tight_layout()
    return figure


def plot_vlm_curve(history: list[dict]):
    """The VLM stage's localisation error on unseen scenes over training: the tower's own pointing (its seeing head)
    and the answers to "where is the <colour> cube?", against always answering the average place."""
    import matplotlib.pyplot as plt

    steps = [entry["step"] for entry in history]
    figure, axis = plt.subplots(figsize=(6, 3.2))
    seeing = [entry.get("seeing_mm_mean", math.nan) for entry in history]
    if not all(math.isnan(value) for value in seeing):  # a stage with a seeing head (and a tower phase) has both
        axis.plot(steps, seeing, marker="s", color="tab:green", label="the tower pointing (seeing head)")
    answered = [entry for entry in history if not math.isnan(entry.get("where_mm_mean", math.nan))]
    axis.plot([e["step"] for e in answered], [e["where_mm_mean"] for e in answered], marker="o",
              label='answer: mean error')
    if all("where_mm_p90" in e for e in answered):
        axis.plot([e["step"] for e in answered], [e["where_mm_p90"] for e in answered], marker=".", alpha=0.6,
                  label="answer: 90th percentile")
    if "average_answer_mm" in history[-1]:
        axis.axhline(history[-1]["average_answer_mm"], color="grey", linestyle="--", label="always the average place")
    axis.set(xlabel="training step", ylabel="error on unseen scenes (mm)",
             title="Finding each cube, on scenes it never saw")
    axis.legend(fontsize=8)
    figure.tight_layout()
    return figure
