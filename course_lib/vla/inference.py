"""Greedy action decoding: the model writes ``chunk_size * 6`` action tokens, we turn them back into joints.

Two choices worth knowing:

* Logits outside the 256 action ids are masked to ``-inf`` before the argmax. A half-trained model may
  prefer ``</s>`` or a word; one such token would leave a hole in the action chunk (or crash the decoder),
  and on a robot "no number" is not an option. Restricting the choice makes every output a valid action.
* A KV cache: the prompt (image patches + text) goes through the model once, then each new token only
  attends to the cached keys/values. Upstream OpenVLA under transformers 5 silently drops the image when
  the cache is used (openvla/openvla#346); for this LLaVA the test suite checks that cached and uncached
  decoding give identical tokens.

Works with a plain, a PEFT-wrapped or a merged model: all three take the same ``forward`` arguments.
"""

from __future__ import annotations

import numpy as np
import torch
from transformers import LlavaProcessor

from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.prompt import build_batch


def _check_states(states: np.ndarray) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if not np.isfinite(states).all():
        raise ValueError("state contains NaN or inf; check the robot's joint readings (a disconnected motor?) before asking the policy.")
    return states


def _action_only(logits: torch.Tensor, action_tok: ActionTokenizer) -> torch.Tensor:
    """Greedy choice among the action ids only; returns token ids ``(B,)``."""
    first, last = action_tok.token_range
    return logits[:, first:last + 1].argmax(dim=-1) + first


@torch.no_grad()
def generate_action_tokens(model: torch.nn.Module, batch: dict[str, torch.Tensor], action_tok: ActionTokenizer,
                           n_tokens: int, use_cache: bool = True) -> torch.Tensor:
    """Greedy decoding of ``n_tokens`` action tokens after the prompt in ``batch``; ``(B, n_tokens)`` ids.

    ``use_cache=False`` reruns the whole sequence each step: slower, used to check the cached path.
    """
    input_ids, attention_mask = batch["input_ids"], batch["attention_mask"]
    pixel_values = batch["pixel_values"]
    output = model(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values, use_cache=use_cache)
    chosen = []
    for step in range(n_tokens):
        token = _action_only(output.logits[:, -1].float(), action_tok)
        chosen.append(token)
        if step == n_tokens - 1:
            break
        attention_mask = torch.cat([attention_mask, attention_mask.new_ones(len(token), 1)], dim=1)
        if use_cache:
            output = model(input_ids=token[:, None], attention_mask=attention_mask,
                           past_key_values=output.past_key_values, use_cache=True)
        else:
            input_ids = torch.cat([input_ids, token[:, None]], dim=1)
            output = model(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values, use_cache=False)
    return torch.stack(chosen, dim=1)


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
    """Like :func:`generate_actions`, through an OFT head (:mod:`course_lib.vla.oft`): one pass, no decoding loop."""
    from course_lib.vla.oft import generate_chunk

    batch = prompt_batch(model, processor, state_tok, action_tok, images, instructions, states, max_text_tokens,
                         shows_state)
    head = head.to(next(model.parameters()).device)
    return generate_chunk(model, head, batch, chunk_size, processor.tokenizer.pad_token_id, action_tok)


def predict_action(model: torch.nn.Module, processor: LlavaProcessor, state_tok: ActionTokenizer,
                   action_tok: ActionTokenizer, image: np.ndarray, instruction: str, state: np.ndarray,
                   chunk_size: int = 1) -> np.ndarray:
    """One frame ``(H, W, 3)``, one instruction, one state ``(6,)`` -> actions ``(chunk_size, 6)``."""
    state = _check_states(state)
    return generate_actions(model, processor, state_tok, action_tok, np.asarray(image)[None], [instruction],
                            state[None], chunk_size)[0]
