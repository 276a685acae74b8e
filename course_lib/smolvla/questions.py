"""What the course's SmolVLM reads and writes in its VLM stage: frames as SmolVLA feeds them, questions, answers.

The question is "where is the <colour> cube?", asked after SmolVLM's single-image layout
(``<fake_token_around_image><global-img><image>…<fake_token_around_image>``); the answer is the cube's place in
centimetres from the corner of the table area (``" 12 34"``, one token per character with the course's tiny
tokenizer), or ``" none"`` when no cube of that colour lies on the table.
"""

from __future__ import annotations

import re

import numpy as np
import torch

from course_lib.smolvla.backbone import SPECIAL_TOKENS
from course_lib.vla.base import COLOURS
from course_lib.vla.questions import TABLE_LOW

QUESTION = "where is the {colour} cube?"
NONE_ANSWER = " none"
ABSENT_RATE = 0.2
"""Share of questions about a colour that is not on the table (answer ``" none"``): which cube is meant matters."""
_ANSWER = re.compile(r"(\d+)\s+(\d+)")


def pixel_values(images: np.ndarray, size: int) -> torch.Tensor:
    """``(N, H, W, 3)`` uint8 frames → ``(N, 3, size, size)`` in [-1, 1], padded as SmolVLA pads its cameras."""
    from lerobot.policies.common.vla_utils import resize_with_pad

    frames = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255
    return resize_with_pad(frames, size, size, pad_value=0) * 2 - 1


def answer_text(xy: np.ndarray) -> str:
    """A table position (metres) as centimetres from the table area's corner: ``" 12 34"``; ``" none"`` if absent."""
    if not np.isfinite(xy).all():
        return NONE_ANSWER
    centimetres = np.clip(np.rint(100 * (xy - np.asarray(TABLE_LOW))), 0, None).astype(int)
    return f" {centimetres[0]:02d} {centimetres[1]:02d}"


def parse_answer(text: str) -> np.ndarray:
    """The position (metres) an answer names; NaN when it names none (``" none"``, or something unreadable)."""
    match = _ANSWER.search(text)
    if not match:
        return np.full(2, np.nan)
    return np.asarray(TABLE_LOW) + np.array([int(match.group(1)), int(match.group(2))]) / 100


def prompt_ids(tokenizer, image_tokens: int, colour: str) -> list[int]:
    """SmolVLM's single-image layout (``<fake><global-img><image>…<fake>``), then the question."""
    ids = tokenizer.convert_tokens_to_ids
    around, global_image = ids(SPECIAL_TOKENS["fake_image_token"]), ids(SPECIAL_TOKENS["global_image_token"])
    image = ids(SPECIAL_TOKENS["image_token"])
    return [around, global_image, *[image] * image_tokens, around, *tokenizer(QUESTION.format(colour=colour)).input_ids]


def question_batch(tokenizer, image_tokens: int, renders, indices: np.ndarray, rng: np.random.Generator) -> dict:
    """``input_ids``, ``attention_mask`` and ``labels`` (answers only) for one question per scene, padded right."""
    rows, labels = [], []
    for index in indices:
        present = [c for c, on in zip(COLOURS, renders.on_table[index]) if on]
        absent = [c for c in COLOURS if c not in present]
        ask_absent = not present or (absent and rng.random() < ABSENT_RATE)
        colour = rng.choice(absent if ask_absent else present)
        xy = renders.cube_xy[index, COLOURS.index(colour)] if not ask_absent else np.full(2, np.nan)
        prompt = prompt_ids(tokenizer, image_tokens, colour)
        answer = tokenizer(answer_text(xy)).input_ids + [tokenizer.eos_token_id]
        rows.append(prompt + answer)
        labels.append([-100] * len(prompt) + answer)
    width = max(map(len, rows))
    pad = tokenizer.pad_token_id
    return {"input_ids": torch.tensor([r + [pad] * (width - len(r)) for r in rows]),
            "attention_mask": torch.tensor([[1] * len(r) + [0] * (width - len(r)) for r in rows]),
            "labels": torch.tensor([r + [-100] * (width - len(r)) for r in labels])}


def image_tokens(model, pixels: torch.Tensor) -> torch.Tensor:
    """The connector's image tokens ``(B, T, H)``: what SmolVLA's ``embed_image`` hands its action expert."""
    hidden = model.model.vision_model(pixel_values=pixels).last_hidden_state
    return model.model.connector(hidden)


def ask_where(model, tokenizer, image_tokens_per_image: int, pixels: torch.Tensor, colour: str) -> list[str]:
    """Greedy answers to "where is the <colour> cube?" for each image (same prompt length: no padding needed)."""
    prompt = torch.tensor([prompt_ids(tokenizer, image_tokens_per_image, colour)] * len(pixels))
    with torch.no_grad():
        generated = model.generate(input_ids=prompt, attention_mask=torch.ones_like(prompt),
                                   pixel_values=pixels[:, None], max_new_tokens=8, do_sample=False,
                                   pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id)
    return tokenizer.batch_decode(generated[:, prompt.shape[1]:], skip_special_tokens=True)
