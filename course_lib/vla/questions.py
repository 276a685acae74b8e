"""Questions about the scene: the vision-language half of the course's base model.

A real VLA starts from a VLM that has already learned, from captioned images, to see and to name
what it sees; robot data then teaches it to act. The course's base has no such start, and a vision
transformer trained from scratch on robot frames alone learns slowly to *look*: early in
pretraining it predicts the same first motion whatever the scene shows. So the base also learns to
answer one kind of visual question, with labels only a simulator can give:

    <s><image>… In: Where is the red cube?\\nOut: <x token> <y token></s>

The answer is the cube's table position, written with the same 256 number tokens as the actions
(one bin ≈ 1.6 mm over the table). Only pretraining asks these questions; fine-tuning, like a
real robot's data, has actions only.

The VLM stage (:mod:`course_lib.vla.vlm`) asks more, about the random scenes of
:mod:`course_lib.vla.renders`, each answered exactly by the simulator (:data:`SCENE_QUESTIONS`): where
a named cube is, which cubes are on the table, where the gripper is, whether it is open, whether a
named cube is in the bin. Numbers are answered with number tokens, the rest with words.
"""

from __future__ import annotations

import re

import numpy as np
import torch

from course_lib.vla.base import COLOURS as CUBE_COLORS  # the simulator's colours, in its order
from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.prompt import assemble_batch, image_token_count

QUESTION = "In: Where is the {colour} cube?\nOut:"
SCENE_QUESTIONS = {
    "where": QUESTION,
    "colours": "In: Which cubes are on the table?\nOut:",
    "gripper": "In: Where is the gripper?\nOut:",
    "open": "In: Is the gripper open?\nOut:",
    "in_bin": "In: Is the {colour} cube in the bin?\nOut:",
}
QUESTION_MIX = {"where": 0.5, "colours": 0.125, "gripper": 0.125, "open": 0.125, "in_bin": 0.125}
"""How often each question is asked. Finding a named cube is what the policy needs most, so it is half."""
YES, NO = " yes", " no"
TABLE_LOW = (-0.10, -0.20)
"""Corner of the table area (metres, world frame) the answers cover: every reachable cube and the bin."""
TABLE_HIGH = (0.30, 0.30)
_COLOUR = re.compile(r"\bthe (\w+) (?:cube|block)\b")
_CACHE_ATTRIBUTE = "_course_question_cache"


def position_tokenizer(vocab_size: int) -> ActionTokenizer:
    """x, y in metres ↔ the vocabulary's number tokens, over the fixed table area."""
    return ActionTokenizer(low=np.array(TABLE_LOW), high=np.array(TABLE_HIGH), vocab_size=vocab_size)


def colour_of(instruction: str) -> str:
    """The colour an instruction names ("pick the red cube …" → "red"), or a ValueError."""
    match = _COLOUR.search(instruction)
    if not match:
        raise ValueError(f"no '<colour> cube' in the instruction {instruction!r}")
    return match.group(1)


def _question_ids(processor, colour: str, question: str = QUESTION) -> list[int]:
    """``<s>``, the image tokens and the question's tokens, cached per question text."""
    text = question.format(colour=colour)
    cache = processor.__dict__.setdefault(_CACHE_ATTRIBUTE, {})
    if text not in cache:
        tokenizer = processor.tokenizer
        image_id = tokenizer.convert_tokens_to_ids(processor.image_token)
        ids = tokenizer(text, add_special_tokens=False).input_ids
        cache[text] = [tokenizer.bos_token_id] + [image_id] * image_token_count(processor) + ids
    return cache[text]


def _words(processor, text: str) -> list[int]:
    return processor.tokenizer(text, add_special_tokens=False).input_ids


def scene_question(processor, renders, index: int, kind: str, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """(prompt ids, answer ids + ``</s>``) of one ``kind`` of question about scene ``index`` of ``renders``."""
    eos = processor.tokenizer.eos_token_id
    position_tok = position_tokenizer(len(processor.tokenizer))
    present = np.flatnonzero(np.isfinite(renders.cube_xy[index, :, 0]))
    colour = CUBE_COLORS[int(rng.choice(present))]
    if kind == "in_bin" and renders.in_bin[index].any() and rng.random() < 0.5:
        colour = CUBE_COLORS[int(np.flatnonzero(renders.in_bin[index])[0])]  # ask about the binned cube half the time
    prompt = _question_ids(processor, colour, SCENE_QUESTIONS[kind])
    if kind == "where":
        answer = position_tok.encode(renders.cube_xy[index, CUBE_COLORS.index(colour)].astype(np.float64)).tolist()
    elif kind == "gripper":
        answer = position_tok.encode(renders.gripper_xyz[index, :2].astype(np.float64)).tolist()
    elif kind == "colours":
        answer = _words(processor, "".join(f" {CUBE_COLORS[i]}" for i in np.flatnonzero(renders.on_table[index])))
    elif kind == "open":
        answer = _words(processor, YES if renders.gripper_open[index] else NO)
    else:
        answer = _words(processor, YES if renders.in_bin[index, CUBE_COLORS.index(colour)] else NO)
    return prompt, answer + [eos]


def scene_question_batch(processor, images: np.ndarray, renders, indices: np.ndarray, rng: np.random.Generator,
                         kinds: list[str] | None = None) -> dict[str, torch.Tensor]:
    """A batch of questions about scenes ``indices`` (``images`` already at the model's size).

    ``kinds`` fixes each question's kind; by default they are drawn from :data:`QUESTION_MIX`.
    """
    if kinds is None:
        kinds = rng.choice(list(QUESTION_MIX), size=len(indices), p=list(QUESTION_MIX.values())).tolist()
    pairs = [scene_question(processor, renders, int(index), kind, rng) for index, kind in zip(indices, kinds)]
    return assemble_batch(processor, images, [prompt for prompt, _ in pairs], [answer for _, answer in pairs])


def build_question_batch(processor, images: np.ndarray, colours: list[str],
                         positions: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """Model inputs for "where is the <colour> cube?"; with ``positions`` (B, 2), labels on the answer only."""
    position_tok = position_tokenizer(len(processor.tokenizer))
    answers = None
    if positions is not None:
        ids = position_tok.encode(np.asarray(positions, dtype=np.float64))
        answers = [row.tolist() + [processor.tokenizer.eos_token_id] for row in ids]
    return assemble_batch(processor, images, [_question_ids(processor, colour) for colour in colours], answers)


def ask_where(model, processor, images: np.ndarray, colours: list[str]) -> np.ndarray:
    """The model's answer, (B, 2) metres: where it sees each named cube (greedy, number tokens only)."""
    from course_lib.vla.decoding import generate_action_tokens

    position_tok = position_tokenizer(len(processor.tokenizer))
    batch = build_question_batch(processor, images, colours)
    device = next(model.parameters()).device
    model.eval()
    tokens = generate_action_tokens(model, {k: v.to(device) for k, v in batch.items()}, position_tok, 2)
    return position_tok.decode(tokens.cpu().numpy())
