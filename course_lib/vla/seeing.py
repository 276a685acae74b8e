"""The vision tower's own lesson: point at each cube and at the gripper, supervised by the simulator.

Answering "where is the green cube?" in number tokens asks two things at once: the tower must find the cube,
and the language model must learn to read the place off the image tokens and write it as a token. Trained from
scratch on a CPU, the second hides the first: for thousands of steps the answers stay near the average place,
and the tower gets almost no signal. Vision towers of real VLMs are trained apart first (SigLIP on image-text
pairs; OWL-ViT and PaliGemma's detection data on boxes) before any language model reads them.

The course does the same with the simulator's labels, inside the VLM stage: a :class:`SeeingHead` beside the
language model reads the projected image tokens (exactly what the language model reads) and, for each of the
five cube colours and the gripper, weighs the tokens (a softmax over the grid: *which cell is it in*) and
averages what they say about the position (*where within it*). Its error against the true position is added
to the answer loss, so the tokens learn to carry "a green cube, here"; the head is then thrown away, and the
language model and the robot policy read tokens that already locate things. (A spatial soft-argmax, as in
Levine et al. 2016's visuomotor policies, with a learnt value per cell instead of the cell's centre.)
"""

from __future__ import annotations

import numpy as np
import torch

from course_lib.vla.base import COLOURS
from course_lib.vla.questions import TABLE_HIGH, TABLE_LOW

TARGETS = COLOURS + ("gripper",)
"""What the head points at, in this order: each cube colour, then the grasp point between the jaws."""
HEAD_FILE = "seeing_head.safetensors"


class SeeingHead(torch.nn.Module):
    """Image tokens ``(B, T, H)`` -> table positions ``(B, len(TARGETS), 2)``, normalised to [-1, 1]."""

    def __init__(self, hidden_size: int):
        super().__init__()
        self.readout = torch.nn.Linear(hidden_size, 3 * len(TARGETS))

    def forward(self, image_tokens: torch.Tensor) -> torch.Tensor:
        per_token = self.readout(image_tokens).unflatten(-1, (len(TARGETS), 3))  # (B, T, K, 3)
        which_cell = per_token[..., 0].softmax(dim=1)
        return (which_cell[..., None] * per_token[..., 1:]).sum(dim=1)


def _table_bounds() -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(TABLE_LOW, dtype=np.float32), np.asarray(TABLE_HIGH, dtype=np.float32)


def normalised_targets(renders, indices: np.ndarray) -> torch.Tensor:
    """``(B, K, 2)`` true positions of :data:`TARGETS` in scenes ``indices``, in [-1, 1]; NaN for absent cubes."""
    low, high = _table_bounds()
    metres = np.concatenate([renders.cube_xy[indices], renders.gripper_xyz[indices, None, :2]], axis=1)
    return torch.from_numpy(2 * (metres - low) / (high - low) - 1)


def to_metres(normalised: torch.Tensor) -> np.ndarray:
    low, high = _table_bounds()
    return (normalised.detach().cpu().numpy() + 1) / 2 * (high - low) + low


def image_tokens_of(output, batch_size: int) -> torch.Tensor:
    """The projected image tokens ``(B, T, H)`` of a forward pass (transformers returns them flattened)."""
    tokens = output.image_hidden_states
    return tokens.reshape(batch_size, -1, tokens.shape[-1])


def seeing_loss(head: SeeingHead, image_tokens: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean L1 (normalised units) between the head's positions and the targets that exist in each scene."""
    present = torch.isfinite(targets[..., 0])
    error = (head(image_tokens) - torch.nan_to_num(targets)).abs().sum(dim=-1)
    return (error * present).sum() / present.sum().clamp(min=1)


def seeing_errors_mm(model, processor, head: SeeingHead, images: np.ndarray, renders,
                     batch_size: int = 100) -> np.ndarray:
    """``(N, K)`` distance (mm) between the head's positions and the truth on ``renders``; NaN where absent."""
    from course_lib.vla.prompt import pixel_values_from_frames

    model.eval()
    seen = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            pixels = pixel_values_from_frames(processor, images[start:start + batch_size])
            features = model.model.get_image_features(pixel_values=pixels).pooler_output
            seen.append(to_metres(head(torch.stack(list(features)))))
    truth = to_metres(normalised_targets(renders, np.arange(len(renders))))
    return 1000 * np.linalg.norm(np.concatenate(seen) - truth, axis=-1)
