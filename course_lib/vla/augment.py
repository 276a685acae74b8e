"""The one image augmentation the course's VLA trains with: small random shifts (DrQ, Kostrikov et al. 2020).

A camera never sits exactly where it stood while recording; shifting each training frame by a few pixels
(the border repeated) teaches the model that a cube a few pixels off is the same cube in the same place
relative to the table. The VLA runs and the VLM stage both use it.
"""

from __future__ import annotations

import numpy as np

MAX_SHIFT_PX = 4


def random_shift(images: np.ndarray, rng: np.random.Generator, max_shift: int = MAX_SHIFT_PX) -> np.ndarray:
    """Shift each image by up to ``max_shift`` pixels each way, repeating the border (DrQ's augmentation)."""
    n, height, width, _ = images.shape
    padded = np.pad(images, ((0, 0), (max_shift, max_shift), (max_shift, max_shift), (0, 0)), mode="edge")
    offsets = rng.integers(0, 2 * max_shift + 1, size=(n, 2))
    return np.stack([padded[i, dy:dy + height, dx:dx + width] for i, (dy, dx) in enumerate(offsets)])
