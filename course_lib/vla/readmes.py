"""The READMEs shipped beside the course's VLA weights (``data/vla_vlm``, ``data/vla_base``), written from the run.

Each says what the weights are, the commands and seed that rebuild them, and the figures measured on them, so
a shipped artefact never carries numbers typed by hand. ``sizes`` is the study's
:class:`~course_lib.vla.study.StudySizes` at the scale it ran.
"""

from __future__ import annotations

from course_lib.config import CourseConfig
from course_lib.vla.datasets import HELD_OUT_COLOR, PRETRAIN_COLORS


def _vlm_row(h: dict) -> str:
    """One evaluation of the VLM stage; in the tower's own phase only the seeing head's error exists yet."""
    seeing = f"{h['seeing_mm_mean']:.0f}" if "seeing_mm_mean" in h else "–"
    if h.get("colours_accuracy") is None:
        return f"| {h['step']} | {seeing} | – | – | – | – | – | – |"
    return (f"| {h['step']} | {seeing} | {h['where_mm_mean']:.0f} | {h['where_mm_p90']:.0f} | "
            f"{h['where_mm_by_colour']['green']:.0f} | {100 * h['colours_accuracy']:.0f} % | "
            f"{100 * h['in_bin_accuracy']:.0f} % | {100 * h['open_accuracy']:.0f} % |")


def vlm_readme(course: CourseConfig, sizes, progress: dict) -> str:
    """``data/vla_vlm/README.md``: how the VLM stage was trained, how to rebuild it, its curve on unseen scenes."""
    rows = [_vlm_row(h) for h in progress["history"]]
    return f"""# The VLM stage of the course's VLA

The vision-language model the course's VLA base starts from (`course_lib.vla.vlm`): the base's architecture
({sizes.model.vision_tower} tower, {sizes.model.image_shape[0]}×{sizes.model.image_shape[1]}-pixel images), trained only on questions about random
simulator renders (`course_lib.vla.renders`: one to three cubes of all five colours, the arm anywhere, light and
front camera varied), never on an action. Its first {sizes.vlm_tower_steps} of {sizes.vlm_steps} steps train the
tower alone to point at each cube and at the gripper (`course_lib.vla.seeing`); then the language model learns to
answer. Kept here: the checkpoint with the lowest "where" error on 300 scenes no training shard holds
(step {progress['best_step']} of {sizes.vlm_steps}; `vlm_progress.json` has every evaluation). Rebuild it (a killed
run resumes; seed {course.seed}):

    COURSE_SCALE={course.scale} COURSE_SEED={course.seed} python -m course_lib.vla.study --only vlm
    COURSE_SCALE={course.scale} python -m course_lib.vla.study --ship-vlm

Measured on the unseen scenes at each evaluation: the seeing head's mean error over the cubes; the mean and
90th-percentile error of the answer to "where is the <colour> cube?", green alone; the share of exactly right
answers to the other questions.
Always answering the average place scores {progress["history"][-1].get("average_answer_mm", float("nan")):.0f} mm: a model below that line is looking.

| step | seeing head (mm) | where, mean (mm) | where, p90 (mm) | green (mm) | which cubes | in the bin | gripper open |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""


def results_table(results: dict) -> str:
    """The study's results as a Markdown table: successes, 95 % interval, wrong-cube picks."""
    rows = [f"| {name} | {r['successes']}/{r['n']} | {100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f} % | "
            f"{r['wrong_cube']} |" for name, r in results.items()] or ["| (not evaluated yet) | | | |"]
    return "\n".join(["| condition | successes | 95 % interval | wrong cube |", "|---|---|---|---|", *rows])


def base_readme(course: CourseConfig, sizes, results: dict) -> str:
    """``data/vla_base/README.md``: the two stages, the rebuild commands and the measured success table."""
    model = sizes.model
    return f"""# The course's pretrained VLA base

A small vision-language-action model: a {model.vision_tower} vision tower ({model.image_shape[0]}×{model.image_shape[1]}-pixel images), a
projector and a Llama-style language model, built from transformers' own classes
(`FastVlmForConditionalGeneration` with a timm tower; `course_lib.vla.base`). Made in two stages, as real VLAs are:

1. **VLM stage** (`course_lib.vla.vlm`, {sizes.vlm_steps} steps): questions about random simulator renders --
   where is the <colour> cube, which cubes are on the table, where is the gripper, is it open, is the <colour>
   cube in the bin -- on all five colours, with no action in sight.
2. **Robot pretraining** (`course_lib.vla.train --regime pretrain --init-dir <vlm>`, {sizes.pretrain_steps} steps):
   {sizes.pretrain_episodes} simulated expert demonstrations of every task except the held-out `{HELD_OUT_COLOR}`
   cube ({", ".join(PRETRAIN_COLORS)}), each with one other cube on the table.

Seed {course.seed}. Weights are safetensors; `action_tokenizer.json` / `state_tokenizer.json` hold the bin
statistics; `vision.json` holds what the model sees on scenes no training shard holds.

Rebuild it (a killed step resumes where it stopped; the run is seeded, but another machine or torch build may
give slightly different weights):

    COURSE_SCALE={course.scale} COURSE_SEED={course.seed} python -m course_lib.vla.study --only record vlm pretrain
    COURSE_SCALE={course.scale} python -m course_lib.vla.study --ship

Measured success over seeded episodes (`python -m course_lib.vla.study --only evaluate`, 95 % Wilson intervals):

{results_table(results)}
"""
