"""Greedy decoding of number tokens: how the model writes an action chunk, or the place of a cube.

Two choices worth knowing:

* Logits outside the 256 number ids are masked to ``-inf`` before the argmax. A half-trained model may
  prefer ``</s>`` or a word; one such token would leave a hole in the action chunk (or crash the decoder),
  and on a robot "no number" is not an option. Restricting the choice makes every output a valid number.
* A KV cache: the prompt (image patches + text) goes through the model once, then each new token only
  attends to the cached keys/values. Upstream OpenVLA under transformers 5 silently drops the image when
  the cache is used (openvla/openvla#346); for this LLaVA the test suite checks that cached and uncached
  decoding give identical tokens.

Works with a plain, a PEFT-wrapped or a merged model: all three take the same ``forward`` arguments.
"""

from __future__ import annotations

import torch

from course_lib.vla.action_tokenizer import ActionTokenizer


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
