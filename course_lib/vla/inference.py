"""From frames, instructions and joint states to actions: the prompt, then greedy tokens or one OFT pass.

The decoding itself (number tokens only, with a KV cache) is :mod:`course_lib.vla.decoding`.
"""

from __future__ import annotations

import numpy as np
import torch
from transformers import LlavaProcessor

from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.decoding import generate_action_tokens
from course_lib.vla.prompt import build_batch


def _check_states(states: np.ndarray) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if not np.isfinite(states).all():
        raise ValueError("state contains NaN or inf; check the robot's joint readings (a disconnected motor?) before asking the policy.")
    return states


def prompt_batch(model: torch.nn.Module, processor: LlavaProcessor, state_tok: ActionTokenizer,
                 action_tok: ActionTokenizer, images: np.ndarray, instructions: list[str], states: np.ndarray,
                 max_text_tokens: int = 64, shows_state: bool = True) -> dict[str, torch.Tensor]:
    """The prompts for a batch of frames, instructions and joint states, on the model's device.

    States outside the tokenizer's statistics are clipped and counted in ``state_tok.clipped_count``;
    ``shows_state=False`` hides them, for a model trained without the state (``state_dropout=1``).
    """
    states = _check_states(states)
    batch = build_batch(processor, state_tok, action_tok, images, instructions, states, max_text_tokens=max_text_tokens,
                        hide_state=np.full(len(states), not shows_state))
    device = next(model.parameters()).device
    return {key: value.to(device) for key, value in batch.items()}


def generate_actions(model: torch.nn.Module, processor: LlavaProcessor, state_tok: ActionTokenizer,
                     action_tok: ActionTokenizer, images: np.ndarray, instructions: list[str], states: np.ndarray,
                     chunk_size: int, max_text_tokens: int = 64, shows_state: bool = True) -> np.ndarray:
    """Actions ``(B, chunk_size, 6)`` in LeRobot units for a batch of frames, instructions and joint states."""
    batch = prompt_batch(model, processor, state_tok, action_tok, images, instructions, states, max_text_tokens,
                         shows_state)
    was_training = model.training
    model.eval()
    try:
        tokens = generate_action_tokens(model, batch, action_tok, chunk_size * action_tok.dim)
    finally:
        model.train(was_training)
    ids = tokens.cpu().numpy().reshape(len(instructions), chunk_size, action_tok.dim)
    return action_tok.decode(ids)


def generate_oft_actions(model: torch.nn.Module, head, processor: LlavaProcessor, state_tok: ActionTokenizer,
                         action_tok: ActionTokenizer, images: np.ndarray, instructions: list[str], states: np.ndarray,
                         chunk_size: int, max_text_tokens: int = 64, shows_state: bool = True) -> np.ndarray:
    """Like :func:`generate_actions`, through an OFT head (:mod:`course_lib.vla.oft`): one pass, no decoding loop.

    A look-first head (one that reads a cue) gets the model's own answer to "where is the named cube?" first.
    """
    from course_lib.vla.look_first import answered_cue
    from course_lib.vla.oft import generate_chunk

    batch = prompt_batch(model, processor, state_tok, action_tok, images, instructions, states, max_text_tokens,
                         shows_state)
    device = next(model.parameters()).device
    head = head.to(device)
    cue = answered_cue(model, processor, images, instructions).to(device) if head.cue_dim else None
    return generate_chunk(model, head, batch, chunk_size, processor.tokenizer.pad_token_id, action_tok, cue)


def predict_action(model: torch.nn.Module, processor: LlavaProcessor, state_tok: ActionTokenizer,
                   action_tok: ActionTokenizer, image: np.ndarray, instruction: str, state: np.ndarray,
                   chunk_size: int = 1) -> np.ndarray:
    """One frame ``(H, W, 3)``, one instruction, one state ``(6,)`` -> actions ``(chunk_size, 6)``."""
    state = _check_states(state)
    return generate_actions(model, processor, state_tok, action_tok, np.asarray(image)[None], [instruction],
                            state[None], chunk_size)[0]
