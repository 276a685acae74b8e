"""The inspect notebook's figures: each returns a Figure with one axes per item it shows."""

import numpy as np
from dataset_fixtures import JOINTS
from matplotlib.figure import Figure

from course_lib import plots


def test_state_vs_action_has_one_panel_per_joint() -> None:
    frames = {"timestamp": np.arange(10) / 30, "state": np.zeros((10, 6)), "action": np.ones((10, 6))}
    fig = plots.plot_state_vs_action(frames, JOINTS)
    assert isinstance(fig, Figure)
    assert [ax.get_title() for ax in fig.axes] == JOINTS


def test_frame_grid_has_one_axes_per_frame() -> None:
    frames = [np.zeros((96, 128, 3), dtype=np.uint8)] * 5
    fig = plots.frame_grid(frames, [f"frame {i}" for i in range(5)])
    assert len(fig.axes) == 5
    assert fig.axes[4].get_title() == "frame 4"


def test_episode_length_histogram_is_in_seconds() -> None:
    fig = plots.episode_length_histogram(np.array([30, 60, 90]), fps=30)
    assert len(fig.axes) == 1
    assert "(s)" in fig.axes[0].get_xlabel()


def test_show_once_leaves_pyplots_open_figures() -> None:
    """A figure still open in pyplot is displayed again at the end of the cell: shown twice."""
    import matplotlib.pyplot as plt

    fig, _ = plt.subplots()
    assert plots.show_once(fig) is fig
    assert fig.number not in plt.get_fignums()
