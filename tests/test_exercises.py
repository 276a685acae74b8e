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
    """Following the hint must not rebind `config`: the notebook's later cells still read it."""
    exercises.check_resumed_recording(None, previous_total=0)
    hint = capsys.readouterr().out
    assert "own name" in hint and not re.search(r"(?<!\w)config =", hint)


def test_mcnemar_by_hand_and_episodes_for_a_narrow_interval(capsys) -> None:
    assert exercises.check_mcnemar_by_hand(0.25, only_a=0, only_b=3)  # 2 · (1/2)³
    assert not exercises.check_mcnemar_by_hand(0.125, only_a=0, only_b=3)  # one tail only
    assert not exercises.check_mcnemar_by_hand(None, only_a=0, only_b=3)
    assert exercises.check_episodes_for_width(94)  # ± 9.9 points at 47/94; 46/92 is ± 10.01
    assert not exercises.check_episodes_for_width(100) and not exercises.check_episodes_for_width(92)
    assert capsys.readouterr().out.splitlines()[0].startswith("✓")


def test_every_checker_rejects_the_mistake_its_hint_warns_about(capsys) -> None:
    """Each hint names a usual mistake; the checker must say ✗ to exactly that answer, and ✓ to the right one."""
    from types import SimpleNamespace

    from lerobot.motors import MotorCalibration

    from course_lib.calibration.exercises import check_degrees
    from course_lib.evaluate import mcnemar_exact, wilson_interval

    mistakes = {
        "a frame at the camera's full size": exercises.check_wrist_frame(np.ones((480, 640, 3), np.uint8), 96, 128),
        "the pan angle in radians": exercises.check_pan_angle(float(np.radians(45.0))),
        "two episodes recorded without resume": exercises.check_resumed_recording(
            SimpleNamespace(kept=2, total_episodes=2), previous_total=10),
        "the spoilers swapped": exercises.check_spoiler_effects({"nudged_cube": "dropped_cube",
                                                                 "dropped_cube": "missed_grasp"}),
        "a spoil too small to fail the check": exercises.check_spoiled_tracking(True),
        "the last step instead of the best": exercises.check_best_step(1000, SimpleNamespace(best_step=400)),
        "the normal approximation's interval": exercises.check_wilson((0.8 - 1.96 * np.sqrt(0.016),
                                                                       0.8 + 1.96 * np.sqrt(0.016))),
        "one tail of McNemar's test": exercises.check_mcnemar_by_hand(mcnemar_exact(0, 3) / 2, only_a=0, only_b=3),
        "the normal approximation's n": exercises.check_episodes_for_width(98),  # 1.96² · 0.25 / 0.1² = 96.04
        "degrees counted from tick 0": check_degrees(
            2500 * 360 / 4095, 2500, MotorCalibration(id=1, drive_mode=0, homing_offset=0, range_min=1000,
                                                       range_max=3000)),
    }
    printed = capsys.readouterr().out.splitlines()
    assert not any(mistakes.values()), [name for name, accepted in mistakes.items() if accepted]
    assert all(line.startswith("✗") for line in printed), printed
    assert exercises.check_wilson(wilson_interval(8, 10)) and exercises.check_best_step(400, SimpleNamespace(best_step=400))
    assert exercises.check_pan_angle(44.5) and exercises.check_spoiled_tracking(False)
    assert check_degrees(500 * 360 / 4095, 2500, MotorCalibration(id=1, drive_mode=0, homing_offset=0, range_min=1000,
                                                                   range_max=3000))


def test_no_hint_gives_away_a_numeric_answer(capsys) -> None:
    exercises.check_wilson(None)
    exercises.check_episodes_for_width(None)
    exercises.check_mcnemar_by_hand(None, only_a=0, only_b=3)
    hints = capsys.readouterr().out
    for answer in ("0.49", "0.94", "94", "0.25", "comb("):
        assert answer not in hints, answer


def test_the_token_checker_rejects_counting_the_bins_upwards(capsys) -> None:
    from course_lib.vla.action_tokenizer import ActionTokenizer

    action_tok = ActionTokenizer(low=np.full(6, -90.0), high=np.full(6, 90.0), vocab_size=1000)
    normalised = np.clip(2 * (10.0 + 90.0) / 180.0 - 1, -1, 1)
    bin_index = int(np.digitize(normalised, np.linspace(-1, 1, 256)))
    assert exercises.check_action_token(action_tok.vocab_size - bin_index, action_tok, 10.0, joint=0)
    assert not exercises.check_action_token(action_tok.vocab_size - 256 + bin_index, action_tok, 10.0, joint=0)


def test_the_lora_checker_on_grouped_key_value_heads_rejects_k_and_v_as_wide_as_q(capsys) -> None:
    """The 04b exercise's mistake: k and v counted hidden x hidden, which only shows where their heads are shared."""
    from course_lib.vla.base import BaseModelConfig, build_base_model, instruction_corpus, train_text_tokenizer

    base = build_base_model(BaseModelConfig.tiny(), train_text_tokenizer(instruction_corpus()))
    grouped = exercises.with_grouped_key_value_heads(base, kv_heads=1)
    text = grouped.config.text_config
    hidden, layers, rank = text.hidden_size, text.num_hidden_layers, 8
    kv_width = hidden * text.num_key_value_heads // text.num_attention_heads
    right = layers * rank * (2 * (hidden + hidden) + 2 * (hidden + kv_width))  # q, o: hidden→hidden; k, v: →kv_width
    as_wide_as_q = layers * rank * 4 * (hidden + hidden)
    assert exercises.check_lora_count(right, grouped, rank=rank)
    assert not exercises.check_lora_count(as_wide_as_q, grouped, rank=rank)
    assert exercises.check_lora_count(as_wide_as_q, base, rank=rank), "in the course's base the mistake would pass"
