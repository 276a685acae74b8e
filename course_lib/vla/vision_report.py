"""What the VLM stage's model sees, measured on scenes no training shard holds.

Every number a learner reads about the vision side comes from here: how far the answer to "where is the
<colour> cube?" lands from the cube (mean, 90th percentile, per colour), how far the tower's own pointer
(:mod:`course_lib.vla.seeing`) lands, how often the yes/no and "which cubes" answers are right, and what
a model that never looks would score (always the average place).
"""

from __future__ import annotations

import math

import numpy as np

from course_lib.vla.base import COLOURS


def model_images(processor, images: np.ndarray) -> np.ndarray:
    """Renders resized to the model's input, with the function the datasets and the policy use."""
    from course_lib.vla.data import resize_frames

    from course_lib.vla.prompt import model_image_shape

    return resize_frames(images, model_image_shape(processor))


def where_answers(model, processor, images: np.ndarray, renders, batch_size: int = 64) -> np.ndarray:
    """(N, 5, 2) the model's answer to "where is the <colour> cube?" for every cube in each scene; NaN where absent."""
    from course_lib.vla.questions import ask_where

    answers = np.full(renders.cube_xy.shape, np.nan)
    scenes, colours = np.nonzero(np.isfinite(renders.cube_xy[..., 0]))
    for start in range(0, len(scenes), batch_size):
        rows, cols = scenes[start:start + batch_size], colours[start:start + batch_size]
        answers[rows, cols] = ask_where(model, processor, images[rows], [COLOURS[c] for c in cols])
    return answers


def localisation_errors_mm(model, processor, images: np.ndarray, renders) -> np.ndarray:
    """(N, 5) distance (mm) between each answer of :func:`where_answers` and the cube; NaN where absent."""
    answers = where_answers(model, processor, images, renders)
    return 1000 * np.linalg.norm(answers - renders.cube_xy, axis=-1)


def answer_accuracy(model, processor, images: np.ndarray, renders, kind: str) -> float:
    """Share of scenes where the greedy answer to a ``kind`` question ("open", "in_bin", "colours") is exactly right.

    One scene at a time: answers differ in length, and a hundred short generations take a second or two.
    """
    import torch

    from course_lib.vla.prompt import pixel_values_from_frames
    from course_lib.vla.questions import scene_question

    rng = np.random.default_rng(0)  # which cube an in_bin question names: the same every evaluation
    model.eval()
    right = 0
    for index in range(len(renders)):
        prompt, answer = scene_question(processor, renders, index, kind, rng)
        tokens = torch.tensor([prompt])
        with torch.no_grad():
            out = model.generate(input_ids=tokens, attention_mask=torch.ones_like(tokens), do_sample=False,
                                 pixel_values=pixel_values_from_frames(processor, images[index:index + 1]),
                                 max_new_tokens=len(answer))
        right += out[0, len(prompt):].tolist() == answer
    return right / len(renders)


def average_answer_mm(renders) -> float:
    """Error (mm) of a model that always answers the average cube position: what "not looking" scores."""
    positions = renders.cube_xy.reshape(-1, 2)
    positions = positions[np.isfinite(positions[:, 0])]
    return float(1000 * np.linalg.norm(positions - positions.mean(axis=0), axis=1).mean())


def vision_report(model, processor, renders, accuracy_scenes: int = 100, seeing_head=None) -> dict:
    """What the model sees on ``renders``: localisation error per colour (mean, p90) and answer accuracies.

    With the stage's ``seeing_head``, also how far the tower itself points from each cube and the gripper.
    """
    images = model_images(processor, renders.images)
    errors = localisation_errors_mm(model, processor, images, renders)
    found = errors[np.isfinite(errors)]
    report = {"where_mm_mean": float(found.mean()), "where_mm_p90": float(np.quantile(found, 0.9)),
              "where_mm_by_colour": {c: _mean_of_finite(errors[:, i]) for i, c in enumerate(COLOURS)},
              "average_answer_mm": average_answer_mm(renders), "scenes": len(renders)}
    if seeing_head is not None:
        report.update(seeing_report(model, processor, seeing_head, images, renders))
    subset = _first(renders, accuracy_scenes)
    for kind in ("open", "in_bin", "colours"):
        report[f"{kind}_accuracy"] = answer_accuracy(model, processor, images[:len(subset)], subset, kind)
    return report


def seeing_report(model, processor, seeing_head, images: np.ndarray, renders) -> dict:
    """How far the tower's own pointer lands from each cube (mean over cubes, and per target with the gripper)."""
    from course_lib.vla.seeing import TARGETS, seeing_errors_mm

    errors = seeing_errors_mm(model, processor, seeing_head, images, renders)
    cubes = errors[:, :len(COLOURS)]
    return {"seeing_mm_mean": float(cubes[np.isfinite(cubes)].mean()),
            "seeing_mm_by_target": {t: _mean_of_finite(errors[:, i]) for i, t in enumerate(TARGETS)}}


def _mean_of_finite(values: np.ndarray) -> float:
    """Mean over the scenes that hold this colour; NaN when none does."""
    found = values[np.isfinite(values)]
    return float(found.mean()) if len(found) else math.nan


def _first(renders, n: int):
    from course_lib.vla.renders import Renders

    return Renders(**{name: value[:n] for name, value in vars(renders).items()})
