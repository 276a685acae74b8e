"""Look first, then act: the cue an OFT head reads beside its action positions (:func:`course_lib.vla.oft.with_cue`).

The base answers "where is the red cube?" within a centimetre on held-out frames, yet its first motion barely
depends on where the cube lies: the answer sits in one prompt and the actions are read from another. Embodied
chain-of-thought (Zawalski et al. 2024) closes that gap by having the VLA *write* what it sees before it acts
and then condition on it. A look-first policy does the same for the one fact that decides a pick: it first
asks itself where the named cube is (two number tokens, greedily), then passes that place to the head.

Training uses the recorded place plus Gaussian noise of about the answer's own error, so the head learns to
trust the cue as much as it deserves; a policy uses the model's answer. The cue is the place normalised to
[-1, 1] over the table area the answers cover (:data:`course_lib.vla.questions.TABLE_LOW`/``TABLE_HIGH``).
"""

from __future__ import annotations

import numpy as np
import torch

from course_lib.vla.base import COLOURS
from course_lib.vla.questions import TABLE_HIGH, TABLE_LOW, ask_where, colour_of

CUE_DIM = 2
"""The cue: the named cube's x and y on the table."""


def cue_from_places(places_m: np.ndarray) -> torch.Tensor:
    """``(B, 2)`` table places in metres -> the head's cue in [-1, 1]."""
    low, high = np.asarray(TABLE_LOW), np.asarray(TABLE_HIGH)
    return torch.as_tensor(2 * (np.asarray(places_m, dtype=np.float64) - low) / (high - low) - 1, dtype=torch.float32)


def training_cue(places_m: np.ndarray, rng: np.random.Generator, noise_mm: float) -> torch.Tensor:
    """The recorded places with Gaussian noise (``noise_mm`` per axis): what the model's answer is like."""
    places_m = np.asarray(places_m, dtype=np.float64)
    return cue_from_places(places_m + rng.normal(0.0, noise_mm / 1000, size=places_m.shape))


def named_colours(instructions: list[str]) -> list[str]:
    """The cube colour each instruction names, or an error saying what a look-first policy needs."""
    colours = []
    for instruction in instructions:
        try:
            colour = colour_of(instruction)
        except ValueError:
            colour = None
        if colour not in COLOURS:
            raise ValueError(f"A look-first policy first finds the cube the instruction names, but {instruction!r} "
                             f"names no cube of a colour it knows ({', '.join(COLOURS)}): say e.g. 'pick the "
                             "green cube and place it in the bin'.")
        colours.append(colour)
    return colours


def answered_cue(model, processor, images: np.ndarray, instructions: list[str]) -> torch.Tensor:
    """The cue a policy feeds: where the model says each instruction's cube is (frames at the model's size)."""
    return cue_from_places(ask_where(model, processor, images, named_colours(instructions)))
