"""OpenVLA's prompt, the training labels, and fast batching.

One example is laid out as (left-padded to the longest in the batch)::

    <s> <image>*N  In: What action should the robot take to {instruction}?\\nState: <6 state tokens>\\nOut:  <K*6 action tokens> </s>
    |---------------------------- prompt: label -100 (not learned) ---------------------------------|  |--- labels: learned ---|

OpenVLA's prompt has no ``State:`` line (it ignores proprioception); the course adds the joint state as
tokens, as pi0-FAST does. The loss is only on the action tokens and the final ``</s>``, so the model learns
to *answer*, not to repeat the question. Padding goes on the LEFT so that the last position of every row is
the real end of the prompt, which is where generation continues -- one layout for training and inference.

:func:`build_batch` runs on every training step, so it avoids the generic processor: tokenized prompt pieces
are cached per instruction and pixel values are computed with two tensor ops equal to SigLIP's processor
(rescale by 1/255, normalise with mean = std = 0.5).
"""

from __future__ import annotations

import numpy as np
import torch
from transformers import LlavaProcessor

from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.data import frame_problem

PROMPT_HEAD = "In: What action should the robot take to {instruction}?\nState: "
PROMPT_TAIL = "\nOut:"
IGNORE_INDEX = -100  # PyTorch's cross-entropy skips this label
_CACHE_ATTRIBUTE = "_course_prompt_cache"


def prompt_text(processor: LlavaProcessor, instruction: str, state_ids: np.ndarray) -> str:
    """The prompt as text, e.g. to print it or to feed the generic processor; equals what build_batch builds."""
    tokenizer = processor.tokenizer
    state_text = "".join(tokenizer.convert_ids_to_tokens([int(i) for i in state_ids]))
    head = PROMPT_HEAD.format(instruction=instruction)
    return f"{tokenizer.bos_token}{processor.image_token}{head}{state_text}{PROMPT_TAIL}"


def image_token_count(processor: LlavaProcessor) -> int:
    """How many ``<image>`` positions the processor expands one image to: one per patch."""
    size = processor.image_processor.size
    patches = (size["height"] // processor.patch_size) * (size["width"] // processor.patch_size)
    return patches + processor.num_additional_image_tokens


def _prompt_pieces(processor: LlavaProcessor, instruction: str, max_text_tokens: int) -> tuple[list[int], list[int]]:
    """Token ids before and after the state tokens, cached per instruction (tokenizing is the slow part)."""
    cache = processor.__dict__.setdefault(_CACHE_ATTRIBUTE, {})
    if instruction not in cache:
        tokenizer = processor.tokenizer
        head = tokenizer(PROMPT_HEAD.format(instruction=instruction), add_special_tokens=False).input_ids
        tail = tokenizer(PROMPT_TAIL, add_special_tokens=False).input_ids
        if len(head) + len(tail) > max_text_tokens:
            own = len(tokenizer(instruction, add_special_tokens=False).input_ids)
            raise ValueError(
                f"instruction {instruction!r} has {own} tokens, making the prompt text {len(head) + len(tail)} "
                f"tokens, over max_text_tokens={max_text_tokens}. Shorten the instruction, or build the base with "
                "a larger BaseModelConfig.max_text_tokens."
            )
        image_id = processor.tokenizer.convert_tokens_to_ids(processor.image_token)
        cache[instruction] = ([tokenizer.bos_token_id] + [image_id] * image_token_count(processor) + head, tail)
    return cache[instruction]


def model_image_shape(processor: LlavaProcessor) -> tuple[int, int]:
    """``(height, width)`` of the images the model takes, as its processor was saved with."""
    size = processor.image_processor.size
    return int(size["height"]), int(size["width"])


def pixel_values_from_frames(processor: LlavaProcessor, images: np.ndarray) -> torch.Tensor:
    """``(B, H, W, 3)`` uint8 frames at the model's size -> ``(B, 3, H, W)`` float, as SigLIP's processor does."""
    images = np.asarray(images)
    size = processor.image_processor.size
    expected = (size["height"], size["width"], 3)
    problem = frame_problem(images)
    if problem:
        raise ValueError(problem)
    if images.shape[1:] != expected:
        raise ValueError(f"images must be (B, {expected[0]}, {expected[1]}, 3) but are {images.shape}; resize camera "
                         "frames first with course_lib.vla.data.resize_frames.")
    processor_cfg = processor.image_processor
    mean = torch.tensor(processor_cfg.image_mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(processor_cfg.image_std, dtype=torch.float32).view(1, 3, 1, 1)
    pixels = torch.from_numpy(images).permute(0, 3, 1, 2).float() * processor_cfg.rescale_factor
    return (pixels - mean) / std


def _left_pad(rows: list[list[int]], value: int) -> torch.Tensor:
    width = max(len(row) for row in rows)
    return torch.tensor([[value] * (width - len(row)) + row for row in rows], dtype=torch.long)


def build_batch(processor: LlavaProcessor, state_tok: ActionTokenizer, action_tok: ActionTokenizer,
                images: np.ndarray, instructions: list[str], states: np.ndarray,
                actions: np.ndarray | None = None, max_text_tokens: int = 64,
                hide_state: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """Model inputs for a batch: ``input_ids``, ``attention_mask``, ``pixel_values`` (+ ``labels`` with actions).

    ``states`` is ``(B, 6)`` and ``actions`` ``(B, K, 6)`` in LeRobot units; actions become ``K * 6`` tokens,
    time-major (all joints of step 0, then step 1, ...), followed by ``</s>``. Rows where ``hide_state``
    (B,) is true get the pad token in place of each state token: "no reading", for state dropout.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or len(states) != len(instructions) or len(images) != len(instructions):
        raise ValueError(f"got {len(images)} images, {len(instructions)} instructions and states of shape {states.shape}; give one of each per example, states as (B, D).")
    state_ids = state_tok.encode(states)
    if hide_state is not None:
        state_ids[np.asarray(hide_state, dtype=bool)] = processor.tokenizer.pad_token_id
    targets = None if actions is None else _action_targets(action_tok, actions, len(instructions), processor.tokenizer.eos_token_id)
    prompts = []
    for index, instruction in enumerate(instructions):
        head, tail = _prompt_pieces(processor, instruction, max_text_tokens)
        prompts.append(head + state_ids[index].tolist() + tail)
    return assemble_batch(processor, images, prompts, targets)


def assemble_batch(processor: LlavaProcessor, images: np.ndarray, prompts: list[list[int]],
                   answers: list[list[int]] | None) -> dict[str, torch.Tensor]:
    """Left-padded ``input_ids``/``attention_mask``/``pixel_values``; with ``answers``, labels on the answers only.

    Shared by the action prompts and :mod:`course_lib.vla.questions`: one layout for every example the base sees.
    """
    rows = [prompt + ([] if answers is None else answers[i]) for i, prompt in enumerate(prompts)]
    batch = {
        "input_ids": _left_pad(rows, processor.tokenizer.pad_token_id),
        "attention_mask": _left_pad([[1] * len(row) for row in rows], 0),
        "pixel_values": pixel_values_from_frames(processor, images),
    }
    if answers is not None:
        batch["labels"] = _left_pad([[IGNORE_INDEX] * len(p) + a for p, a in zip(prompts, answers)], IGNORE_INDEX)
    return batch


def _action_targets(action_tok: ActionTokenizer, actions: np.ndarray, batch_size: int, eos_id: int) -> list[list[int]]:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 3 or len(actions) != batch_size:
        raise ValueError(f"actions must be (B={batch_size}, chunk_size, {action_tok.dim}) but are {actions.shape}.")
    ids = action_tok.encode(actions).reshape(batch_size, -1)
    return [row.tolist() + [eos_id] for row in ids]
