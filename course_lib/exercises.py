"""Self-checks for the notebooks' exercises.

Each checker takes the learner's answer and prints one line: ``✓`` right, ``✗`` wrong (with a
hint), or ``…`` not attempted yet (the answer is still ``None``). It returns whether the answer is
right, and never raises, so a notebook always runs top to bottom — a workshop can start anywhere.

A hint points at the idea and at the usual mistake, never at the answer or a line to copy; each
checker rejects the mistake its hint warns about (``tests/test_exercises.py`` feeds it to every one).
"""

from __future__ import annotations

import numpy as np


def report_answer(ok: bool | None, success: str, hint: str) -> bool:
    """The one line every checker prints; ``ok=None`` means not attempted yet. Returns ``bool(ok)``."""
    if ok is None:
        print(f"… not attempted yet. Hint: {hint}")
        return False
    print(f"✓ {success}" if ok else f"✗ not yet. Hint: {hint}")
    return ok


def check_wrist_frame(frame: np.ndarray | None, height: int, width: int) -> bool:
    """00_setup, exercise 1: a wrist-camera frame at the scale's size."""
    hint = ("the simulator draws any of its cameras by name, at the size you ask for; ask for this scale's size, "
            "not the camera's full resolution")
    if frame is None:
        return report_answer(None, "", hint)
    frame = np.asarray(frame)
    shape_ok = frame.shape == (height, width, 3) and frame.dtype == np.uint8
    return report_answer(shape_ok and frame.std() > 0, f"a {height}×{width} colour image from the wrist camera", hint)


def check_pan_angle(measured_pan_deg: float | None, commanded_deg: float = 45.0) -> bool:
    """00_setup, exercise 2: the shoulder reached the commanded pan angle (in degrees)."""
    hint = ("LeRobot's joint units are degrees, not radians; and a motor needs time to reach its target: keep "
            "sending the same action, then read the joint state the last step returned")
    if measured_pan_deg is None:
        return report_answer(None, "", hint)
    error = abs(float(measured_pan_deg) - commanded_deg)
    return report_answer(error < 2.0, f"the shoulder is at {float(measured_pan_deg):.1f}° (within 2° of the target)", hint)


def check_resumed_recording(report, previous_total: int) -> bool:
    """02_record, exercise 1: two more episodes appended to the course dataset."""
    hint = ("without resume the recorder starts the dataset over (and refuses a folder that exists); keep the "
            "course's settings under their own name, since later cells still read them")
    if report is None:
        return report_answer(None, "", hint)
    ok = report.kept == 2 and report.total_episodes == previous_total + 2
    return report_answer(ok, f"the dataset grew from {previous_total} to {report.total_episodes} episodes", hint)


def check_spoiler_effects(answer: dict | None) -> bool:
    """02_record, exercise 2: which spoiler causes which failure."""
    hint = ("ask when each spoiler strikes: before the jaws close on the cube, or while the arm carries it; "
            "the failure names say which moment they judge")
    if answer is None:
        return report_answer(None, "", hint)
    ok = answer == {"nudged_cube": "missed_grasp", "dropped_cube": "dropped_cube"}
    return report_answer(ok, "a nudged cube is a missed grasp; an early release is a drop", hint)


def pan_swings(dataset) -> np.ndarray:
    """How far each episode turns the shoulder: max − min of its ``shoulder_pan`` target, in degrees.

    It depends on where the cube was, so it differs between episodes (their lengths may not: the
    scripted expert takes the same time for every scene).
    """
    from course_lib.datasets import episode_frames  # LeRobot's dataset stack: only loaded when needed

    swings = [np.ptp(episode_frames(dataset, episode)["action"][:, 0]) for episode in range(dataset.num_episodes)]
    return np.asarray(swings)


def check_widest_pan_swing(answer: int | None, dataset) -> bool:
    """03_inspect, exercise 1: the episode whose ``shoulder_pan`` target spans the widest range."""
    hint = ("a swing is the range a target covers in one episode, its largest value minus its smallest, not its "
            "largest value; compare that range across the episodes")
    if answer is None:
        return report_answer(None, "", hint)
    swings = pan_swings(dataset)
    widest = int(np.argmax(swings))
    ok = int(answer) == widest
    return report_answer(ok, f"episode {widest} turns the shoulder through {swings[widest]:.1f}°, the widest", hint)


def check_spoiled_tracking(tracking_ok: bool | None) -> bool:
    """03_inspect, exercise 2: the tracking check must fail on spoiled actions."""
    hint = ("the check compares what was commanded with what the arm measured, with a tolerance: a spoiled "
            "column must be off by far more than that; copy the arrays first, or later cells see the spoiled episode")
    if tracking_ok is None:
        return report_answer(None, "", hint)
    return report_answer(not tracking_ok, "the check caught the shifted elbow column", hint)


def check_best_step(answer: int | None, result) -> bool:
    """04_finetune, exercise 1: the step of the kept checkpoint."""
    hint = ("the run keeps the checkpoint of lowest validation loss, which need not be its last step: the "
            "training result says which step that was")
    if answer is None:
        return report_answer(None, "", hint)
    return report_answer(int(answer) == result.best_step, f"step {result.best_step} had the lowest validation loss", hint)


def check_wilson(interval) -> bool:
    """04_finetune, exercise 2: the 95 % Wilson interval of 8/10."""
    hint = ("use the interval this course reports rates with; the textbook p ± 1.96·√(p(1−p)/n) is wrong for few "
            "episodes (for 8/10 it even passes 100 %)")
    if interval is None:
        return report_answer(None, "", hint)
    low, high = interval
    ok = abs(low - 0.490) < 0.005 and abs(high - 0.943) < 0.005
    return report_answer(ok, "8/10 is compatible with 49–94 %: it overlaps 6/10's interval, so no clear winner", hint)


def check_mcnemar_by_hand(p_value: float | None, only_a: int, only_b: int) -> bool:
    """05_evaluate, exercise 1: the exact McNemar p-value of a discordant split, computed by hand."""
    from course_lib.evaluate import mcnemar_exact

    hint = ("only the discordant episodes carry information, each a fair coin if the policies are equally good; "
            "the p-value is the chance of a split at least this lopsided in either direction, not in one")
    if p_value is None:
        return report_answer(None, "", hint)
    expected = mcnemar_exact(only_a, only_b)
    return report_answer(abs(float(p_value) - expected) < 1e-6,
                         f"p = {expected:.3g}: a split this lopsided happens that often by luck alone", hint)


def check_episodes_for_width(n_episodes: int | None, half_width: float = 0.10) -> bool:
    """05_evaluate, exercise 2: the fewest episodes (an even number, half of them successes) for which the
    95 % Wilson interval is at most ± ``half_width``."""
    from course_lib.evaluate import wilson_interval

    def width(n: int) -> float:
        low, high = wilson_interval(n // 2, n)
        return (high - low) / 2

    expected = next(n for n in range(2, 10_000, 2) if width(n) <= half_width)
    hint = (f"the interval narrows like 1/√n: try a few even n, then home in on the smallest whose half-width is at "
            f"most {half_width:g}; the normal approximation's n is not the Wilson interval's")
    if n_episodes is None:
        return report_answer(None, "", hint)
    return report_answer(int(n_episodes) == expected,
                         f"{expected} episodes: that is why the course's benchmarks run 100 per policy", hint)


def check_action_token(answer: int | None, action_tok, value: float, joint: int) -> bool:
    """04b_finetune_vla, exercise 1: the token id of one joint value, by OpenVLA's rule, by hand."""
    hint = ("first put the value on [−1, 1] with the joint's 1st and 99th percentiles; OpenVLA's bins then fill "
            "the very end of the vocabulary counting down, so a higher bin is a lower token id")
    if answer is None:
        return report_answer(None, "", hint)
    others_at_low = np.array(action_tok.low, dtype=float)
    others_at_low[joint] = value
    expected = int(action_tok.bins_to_tokens(action_tok.encode_bins(others_at_low))[joint])
    return report_answer(int(answer) == expected, f"{value:g} on joint {joint} is token {expected}", hint)


def with_grouped_key_value_heads(model, kv_heads: int | None = None):
    """A fresh copy of a course VLA base whose language model shares ``kv_heads`` key/value heads (default: half
    its query heads) among its query heads: grouped-query attention, as in the course's SmolVLM (4 query heads,
    2 key/value heads).

    For 04b's LoRA exercise: in the course's own base every head has its own keys and values, so counting
    k and v as wide as q would go unnoticed there. The weights are random: only the shapes matter.
    """
    import copy

    config = copy.deepcopy(model.config)
    heads = config.text_config.num_attention_heads
    kv_heads = kv_heads or max(1, heads // 2)
    if heads % kv_heads:
        raise ValueError(f"{heads} query heads cannot share {kv_heads} key/value heads evenly: pick a divisor of {heads}")
    config.text_config.num_key_value_heads = kv_heads
    return type(model)(config)


def check_lora_count(answer: int | None, model, rank: int = 8) -> bool:
    """04b_finetune_vla, exercise 2: trainable parameters of LoRA rank ``rank`` on the language model's q/k/v/o."""
    import copy

    from course_lib.vla.base import count_parameters
    from course_lib.vla.lora import LoraSettings, add_lora

    hint = ("LoRA puts two thin matrices beside each adapted projection, one from its input down to r numbers and "
            "one from those up to its output; with grouped key/value heads k and v are narrower than q and o, so "
            "read each projection's own sizes, not the hidden size")
    if answer is None:
        return report_answer(None, "", hint)
    expected = count_parameters(add_lora(copy.deepcopy(model), LoraSettings(r=rank)))[0]
    return report_answer(int(answer) == expected, f"rank {rank} on q/k/v/o trains {expected:,} parameters", hint)
