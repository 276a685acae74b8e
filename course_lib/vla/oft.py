"""OpenVLA-OFT's recipe beside the token one: a whole chunk in one pass, continuous actions, an L1 loss.

Token decoding writes a chunk of 10 steps as 60 tokens, one forward pass each. OpenVLA-OFT (Kim, Finn, Liang
2025) instead appends empty *action positions* to the prompt, runs the language model once, and reads every
action from those positions' last hidden states with a small MLP: no bins (the answer is continuous), an L1
loss on the normalised actions, and one pass per chunk whatever its length. On LIBERO that lifted OpenVLA
from 76.5 % to 97.1 % at 26 times the throughput.

Two simplifications for a CPU, said plainly: one action position per time step (not one per joint: a
six times shorter sequence, the head outputs the six joints of its step), and the language model's usual
causal attention (OFT lets the action positions see each other; here each sees the prompt and the positions
before it). The head is saved beside the model as ``oft_head.safetensors``; under LoRA it trains with the
adapters, as in OFT's own fine-tuning.

**Look first** (``cue_dim=2``): a head can also read a *cue* beside the hidden states, the place where the model
itself said the named cube is (its answer to "where is the <colour> cube?", :mod:`course_lib.vla.questions`),
as two numbers. Embodied chain-of-thought (Zawalski et al. 2024) has OpenVLA write such facts -- the object's
box, the gripper's place -- before its actions and then condition on them; here the one fact that decides a pick
is written first and read by the head. Training feeds the true place with a little noise (the answer is never
exact), a policy feeds the model's answer.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from course_lib.vla.action_tokenizer import ActionTokenizer

HEAD_FILE = "oft_head.safetensors"
HEAD_CONFIG = "oft_head.json"
HEADS = ("tokens", "oft")
"""``tokens``: OpenVLA's action tokens, decoded one by one; ``oft``: this module's parallel continuous head."""


class OFTHead(nn.Module):
    """The last hidden state of each action position -> that step's six joint targets, normalised to [-1, 1].

    With ``cue_dim`` > 0 every step also reads the same cue (``(B, cue_dim)``, e.g. the cube's place in [-1, 1]).
    """

    def __init__(self, hidden_size: int, action_dim: int = 6, cue_dim: int = 0):
        super().__init__()
        self.hidden_size, self.action_dim, self.cue_dim = hidden_size, action_dim, cue_dim
        self.net = nn.Sequential(nn.LayerNorm(hidden_size), nn.Linear(hidden_size + cue_dim, hidden_size), nn.GELU(),
                                 nn.Linear(hidden_size, action_dim))

    def forward(self, hidden: torch.Tensor, cue: torch.Tensor | None = None) -> torch.Tensor:
        if (cue is None) != (self.cue_dim == 0):
            raise ValueError(f"this head reads a cue of {self.cue_dim} numbers; got "
                             f"{'none' if cue is None else tuple(cue.shape)}.")
        features = self.net[0](hidden)
        if cue is not None:
            features = torch.cat([features, cue[:, None, :].to(features.dtype).expand(-1, hidden.shape[1], -1)], -1)
        return self.net[3](self.net[2](self.net[1](features)))


def new_head(model, action_dim: int = 6, cue_dim: int = 0) -> OFTHead:
    return OFTHead(model.config.text_config.hidden_size, action_dim, cue_dim)


def with_cue(head: OFTHead, cue_dim: int) -> OFTHead:
    """``head`` made to read a cue, predicting exactly what it did until training teaches it the cue's use.

    The cue's input weights start at zero, so a base's head keeps what it learnt and the cue only adds.
    """
    if head.cue_dim == cue_dim:
        return head
    if head.cue_dim:
        raise ValueError(f"the head already reads a cue of {head.cue_dim} numbers, not {cue_dim}.")
    grown = OFTHead(head.hidden_size, head.action_dim, cue_dim)
    state = head.state_dict()
    state["net.1.weight"] = torch.cat([state["net.1.weight"], torch.zeros(head.hidden_size, cue_dim)], dim=1)
    grown.load_state_dict(state)
    return grown


def save_head(folder: Path, head: OFTHead) -> None:
    from safetensors.torch import save_file

    save_file({name: value.detach().contiguous() for name, value in head.state_dict().items()}, folder / HEAD_FILE)
    (folder / HEAD_CONFIG).write_text(json.dumps({"hidden_size": head.hidden_size, "action_dim": head.action_dim,
                                                  "cue_dim": head.cue_dim}))


def load_head(folder: Path) -> OFTHead | None:
    """The head saved in ``folder``, or None when the model there decodes tokens."""
    from safetensors.torch import load_file

    if not (Path(folder) / HEAD_FILE).is_file():
        return None
    head = OFTHead(**json.loads((Path(folder) / HEAD_CONFIG).read_text()))
    head.load_state_dict(load_file(Path(folder) / HEAD_FILE))
    return head


def normalise(action_tok: ActionTokenizer, actions: np.ndarray) -> np.ndarray:
    """LeRobot units -> [-1, 1] with the same q01/q99 bounds the token recipe bins with (clipped)."""
    scaled = 2 * (np.asarray(actions, dtype=np.float64) - action_tok.low) / (action_tok.high - action_tok.low) - 1
    return np.clip(scaled, -1.0, 1.0)


def denormalise(action_tok: ActionTokenizer, values: np.ndarray) -> np.ndarray:
    return action_tok.low + (np.clip(values, -1.0, 1.0) + 1) / 2 * (action_tok.high - action_tok.low)


def with_action_positions(batch: dict[str, torch.Tensor], chunk_size: int, pad_id: int) -> dict[str, torch.Tensor]:
    """The prompt batch with ``chunk_size`` empty action positions appended (attended to, never labelled).

    The pad token's embedding serves as the "empty action" input; rotary positions tell the steps apart.
    """
    rows = len(batch["input_ids"])
    filler = torch.full((rows, chunk_size), pad_id, dtype=batch["input_ids"].dtype)
    return {**{k: v for k, v in batch.items() if k != "labels"},
            "input_ids": torch.cat([batch["input_ids"], filler], dim=1),
            "attention_mask": torch.cat([batch["attention_mask"], torch.ones_like(filler)], dim=1)}


def predict_normalised(model, head: OFTHead, batch: dict[str, torch.Tensor], chunk_size: int, pad_id: int,
                       cue: torch.Tensor | None = None) -> torch.Tensor:
    """(B, chunk_size, 6) normalised actions from one forward pass over prompt + action positions."""
    inputs = with_action_positions(batch, chunk_size, pad_id)
    output = model(**inputs, output_hidden_states=True, use_cache=False)
    return head(output.hidden_states[-1][:, -chunk_size:], cue)


def l1_loss(model, head: OFTHead, batch: dict[str, torch.Tensor], targets: np.ndarray, action_tok: ActionTokenizer,
            pad_id: int, cue: torch.Tensor | None = None) -> torch.Tensor:
    """OFT's training loss: mean absolute error between predicted and true normalised actions."""
    goal = torch.as_tensor(normalise(action_tok, targets), dtype=torch.float32)
    return (predict_normalised(model, head, batch, goal.shape[1], pad_id, cue) - goal).abs().mean()


@torch.no_grad()
def generate_chunk(model, head: OFTHead, batch: dict[str, torch.Tensor], chunk_size: int, pad_id: int,
                   action_tok: ActionTokenizer, cue: torch.Tensor | None = None) -> np.ndarray:
    """(B, chunk_size, 6) actions in LeRobot units: one pass, no decoding loop."""
    was_training = model.training
    model.eval()
    head.eval()
    try:
        values = predict_normalised(model, head, batch, chunk_size, pad_id, cue).float().cpu().numpy()
    finally:
        model.train(was_training)
    return denormalise(action_tok, values)
