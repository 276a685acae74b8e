"""The figures of the inspect notebook, and :func:`show_once` for figures made elsewhere.

Each function returns its :class:`~matplotlib.figure.Figure` (closed in pyplot, so a notebook shows
it once, as the cell's value, and tests can count its axes without a display).
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure


def show_once(fig: Figure) -> Figure:
    """Take ``fig`` out of pyplot's open figures and return it, so a notebook shows it once.

    Jupyter displays a figure still open in pyplot at the end of the cell *and* the figure returned
    as the cell's value: twice. Closed, it is shown only as the value (and loops do not pile up
    open figures).
    """
    fig.tight_layout()
    plt.close(fig)
    return fig


def plot_state_vs_action(episode_frames: dict, feature_names: list[str]) -> Figure:
    """One panel per joint: the commanded target (action) and where the arm was (state).

    The state curve should trail the action by a few frames; a gap that never closes points to a
    joint that is blocked, miscalibrated or not the one the action belongs to.
    """
    seconds = episode_frames["timestamp"]
    columns = 3
    rows = math.ceil(len(feature_names) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(12, 2.5 * rows), sharex=True, squeeze=False)
    for joint, (name, ax) in enumerate(zip(feature_names, axes.flat)):
        ax.plot(seconds, episode_frames["action"][:, joint], label="action (target)")
        ax.plot(seconds, episode_frames["state"][:, joint], label="state (measured)", linestyle="--")
        ax.set_title(name)
        ax.set_xlabel("time (s)")
    for ax in axes.flat[len(feature_names) :]:
        ax.remove()
    axes.flat[0].legend(fontsize="small")
    return show_once(fig)


def frame_grid(frames: list[np.ndarray], titles: list[str] | None = None, columns: int = 4) -> Figure:
    """Camera frames (HWC uint8) side by side, e.g. the first, middle and last of an episode."""
    titles = titles or [""] * len(frames)
    columns = min(columns, len(frames))
    rows = math.ceil(len(frames) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3 * columns, 2.4 * rows), squeeze=False)
    for image, title, ax in zip(frames, titles, axes.flat):
        ax.imshow(image)
        ax.set_title(title, fontsize="small")
        ax.axis("off")
    for ax in axes.flat[len(frames) :]:
        ax.remove()
    return show_once(fig)


def episode_length_histogram(lengths: np.ndarray, fps: int) -> Figure:
    """Episode durations in seconds: outliers are often failed or unfinished demonstrations."""
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.hist(np.asarray(lengths) / fps, bins=min(20, max(1, len(lengths))))
    ax.set_xlabel("episode length (s)")
    ax.set_ylabel("episodes")
    return show_once(fig)
