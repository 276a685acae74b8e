"""The exercise checkers reject wrong answers, accept the right one, and never raise."""

import re

import numpy as np
from lerobot.datasets import LeRobotDataset

from course_lib import exercises
from course_lib.datasets import episode_frames


def test_pan_swings_differ_between_episodes(good_dataset: LeRobotDataset) -> None:
    swings = exercises.pan_swings(good_dataset)
    assert len(swings) == good_dataset.num_episodes
    assert len(np.unique(swings)) == len(swings), "an exercise about the widest swing needs distinct swings"


def test_widest_pan_swing_accepts_only_the_right_episode(good_dataset: LeRobotDataset, capsys) -> None:
    widest = int(np.argmax([np.ptp(episode_frames(good_dataset, ep)["action"][:, 0])
                            for ep in range(good_dataset.num_episodes)]))
    assert exercises.check_widest_pan_swing(widest, good_dataset)
    assert capsys.readouterr().out.startswith("✓")
    for wrong in set(range(good_dataset.num_episodes)) - {widest}:
        assert not exercises.check_widest_pan_swing(wrong, good_dataset)
    assert capsys.readouterr().out.startswith("✗")


def test_widest_pan_swing_not_attempted(good_dataset: LeRobotDataset, capsys) -> None:
    assert not exercises.check_widest_pan_swing(None, good_dataset)
    assert capsys.readouterr().out.startswith("… not attempted")


def test_resumed_recording_hint_keeps_the_course_config(capsys) -> None:
    """Copying the hint must not rebind `config`: the notebook's later cells still read it."""
    exercises.check_resumed_recording(None, previous_total=0)
    hint = capsys.readouterr().out
    assert "record_demonstrations" in hint and not re.search(r"(?<!\w)config =", hint)
