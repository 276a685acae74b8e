"""Turn continuous robot actions (and joint states) into language-model tokens and back.

OpenVLA's idea: a language model can only output tokens, so each action dimension is normalised to
[-1, 1] with the dataset's 1st/99th percentiles (q01 -> -1, q99 -> +1, values outside clipped) and
written as one of the LAST 256 ids of the vocabulary, which the course's own tokenizer reserves for
``<act_0>`` ... ``<act_255>``.

The convention is OpenVLA's exactly (``prismatic/vla/action_tokenizer.py``), so that a learner who moves
to ``openvla/openvla-7b`` gets the same tokens for the same normalised values:

* ``np.linspace(-1, 1, 256)`` are bin *edges*: 255 intervals;
* ``d = np.digitize(x, edges)`` is 1 ... 256 (256 only for x = +1 exactly) and the token is ``vocab_size - d``;
* decoding returns the centre of interval ``d - 1``, clipped to the 255 centres.

So 256 token ids are used but only 255 values come back: an off-by-one of the original that is kept on
purpose here. (Some tutorials also normalise with each batch's min/max; then the same action falls into
different bins from batch to batch and the model learns noise. Fixed q01/q99 give every action one token.)

The joint STATE is tokenized into the prompt with a second instance of the same class (as pi0-FAST does);
OpenVLA itself ignores proprioception and sees only the image and the instruction.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ACTION_TOKENIZER_FILE = "action_tokenizer.json"
STATE_TOKENIZER_FILE = "state_tokenizer.json"
MIN_RANGE = 1e-6  # a dimension that never moves still needs a non-zero range to divide by


@dataclass
class ActionTokenizer:
    """Per-dimension uniform binning between ``low`` (q01) and ``high`` (q99), mapped onto token ids.

    ``n_bins`` is the number of token ids (and of bin edges), 256 as in OpenVLA; values decode to the
    ``n_bins - 1`` interval centres.

    ``clipped_count`` counts values outside ``[low, high]`` that were clipped since the last
    :meth:`reset_clipped_count`, so bad or out-of-distribution input is clipped *and counted*, never silent.
    """

    low: np.ndarray
    high: np.ndarray
    vocab_size: int
    n_bins: int = 256
    clipped_count: int = field(default=0, compare=False)

    def __post_init__(self) -> None:
        self.low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape:
            raise ValueError(f"low has {self.low.size} dimensions but high has {self.high.size}; give one q01 and one q99 per dimension.")
        if not (np.isfinite(self.low).all() and np.isfinite(self.high).all()):
            raise ValueError("low/high contain NaN or inf; recompute the statistics from the training dataset.")
        if self.vocab_size < self.n_bins:
            raise ValueError(f"vocab_size {self.vocab_size} is smaller than n_bins {self.n_bins}; the action tokens must fit inside the vocabulary.")
        self.high = np.maximum(self.high, self.low + MIN_RANGE)

    @classmethod
    def from_stats(cls, stats: dict, vocab_size: int, n_bins: int = 256) -> ActionTokenizer:
        """Build from a statistics dict with ``"q01"`` and ``"q99"`` (arrays or lists), e.g. LeRobot's stats."""
        missing = [key for key in ("q01", "q99") if key not in stats]
        if missing:
            raise ValueError(f"statistics lack {missing}; compute q01/q99 per dimension over the training dataset.")
        low = np.asarray(stats["q01"], dtype=np.float64).reshape(-1)
        high = np.asarray(stats["q99"], dtype=np.float64).reshape(-1)
        return cls(low=low, high=np.maximum(high, low + MIN_RANGE), vocab_size=vocab_size, n_bins=n_bins)

    @property
    def dim(self) -> int:
        """Number of dimensions (6 for the SO-100: five joints and the gripper)."""
        return int(self.low.size)

    @property
    def bin_width(self) -> np.ndarray:
        """Width of one bin per dimension, in the original units: the best precision the tokens can express."""
        return (self.high - self.low) / (self.n_bins - 1)

    @property
    def token_range(self) -> tuple[int, int]:
        """``(first_id, last_id)`` inclusive: the ids reserved for bins, the last ``n_bins`` of the vocabulary."""
        return self.vocab_size - self.n_bins, self.vocab_size - 1

    def reset_clipped_count(self) -> None:
        """Start counting clipped values afresh (e.g. at the start of an evaluation episode)."""
        self.clipped_count = 0

    def _check_last_dim(self, array: np.ndarray, what: str) -> None:
        if array.ndim == 0 or array.shape[-1] != self.dim:
            raise ValueError(f"{what} has shape {array.shape} but this tokenizer has {self.dim} dimensions; the last axis must be {self.dim}.")

    @property
    def edges(self) -> np.ndarray:
        """OpenVLA's ``np.linspace(-1, 1, n_bins)``: the bin edges in normalised units."""
        return np.linspace(-1.0, 1.0, self.n_bins)

    def encode_bins(self, values: np.ndarray) -> np.ndarray:
        """Values ``(..., D)`` -> ``np.digitize(x, edges) - 1``, in ``[0, n_bins - 1]``; values outside [low, high]
        are clipped and counted."""
        values = np.asarray(values, dtype=np.float64)
        self._check_last_dim(values, "values")
        if not np.isfinite(values).all():
            raise ValueError("values contain NaN or inf; check the sensor reading or the policy output before tokenizing.")
        self.clipped_count += int(((values < self.low) | (values > self.high)).sum())
        normalized = np.clip(2.0 * (values - self.low) / (self.high - self.low) - 1.0, -1.0, 1.0)
        return np.digitize(normalized, self.edges).astype(np.int64) - 1

    def bins_to_tokens(self, bins: np.ndarray) -> np.ndarray:
        """Bin ``b`` -> token id ``vocab_size - 1 - b``, i.e. OpenVLA's ``vocab_size - digitize(x)``: counted down
        from the end of the vocabulary."""
        return self.vocab_size - 1 - np.asarray(bins, dtype=np.int64)

    def tokens_to_bins(self, token_ids: np.ndarray) -> np.ndarray:
        """Exact inverse of :meth:`bins_to_tokens`; ids outside :attr:`token_range` raise ValueError."""
        token_ids = np.asarray(token_ids, dtype=np.int64)
        first, last = self.token_range
        outside = (token_ids < first) | (token_ids > last)
        if outside.any():
            bad = token_ids[outside][:5].tolist()
            raise ValueError(f"token ids {bad} are not action tokens (valid range {first}..{last}); decode only the generated action tokens.")
        return self.vocab_size - 1 - token_ids

    def encode(self, values: np.ndarray) -> np.ndarray:
        """Values ``(..., D)`` in original units -> token ids ``(..., D)`` (int64)."""
        return self.bins_to_tokens(self.encode_bins(values))

    def decode(self, token_ids: np.ndarray) -> np.ndarray:
        """Token ids ``(..., D)`` -> interval centres in original units ``(..., D)``; within half a bin of the input."""
        token_ids = np.asarray(token_ids)
        self._check_last_dim(token_ids, "token_ids")
        centres = (self.edges[:-1] + self.edges[1:]) / 2.0
        normalized = centres[np.clip(self.tokens_to_bins(token_ids), 0, len(centres) - 1)]
        return (normalized + 1.0) / 2.0 * (self.high - self.low) + self.low

    def to_dict(self) -> dict:
        """The statistics under LeRobot's names (``q01``, ``q99``), so :meth:`from_stats` reads them back."""
        return {"q01": self.low.tolist(), "q99": self.high.tolist(), "vocab_size": self.vocab_size, "n_bins": self.n_bins}

    def save(self, path: str | Path) -> None:
        """Write the statistics as JSON: the model is useless without the exact bins it was trained with."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> ActionTokenizer:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(
                f"{path} not found. The tokenizer statistics must be saved beside the model "
                "(course_lib.vla.action_tokenizer.save_tokenizers). To recompute them, take q01/q99 of the "
                "training dataset's action and observation.state (ActionTokenizer.from_stats) -- with the SAME "
                "dataset the model was trained on, or its tokens will mean different actions."
            )
        data = json.loads(path.read_text())
        if "low" in data:  # written before the statistics took LeRobot's names
            data["q01"], data["q99"] = data.pop("low"), data.pop("high")
        return cls.from_stats(data, vocab_size=int(data["vocab_size"]), n_bins=int(data["n_bins"]))


def save_tokenizers(folder: str | Path, action_tok: ActionTokenizer, state_tok: ActionTokenizer) -> None:
    """Save both tokenizers as ``action_tokenizer.json`` and ``state_tokenizer.json`` in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    action_tok.save(folder / ACTION_TOKENIZER_FILE)
    state_tok.save(folder / STATE_TOKENIZER_FILE)


def load_tokenizers(folder: str | Path) -> tuple[ActionTokenizer, ActionTokenizer]:
    """Load ``(action_tok, state_tok)`` saved by :func:`save_tokenizers`."""
    folder = Path(folder)
    return ActionTokenizer.load(folder / ACTION_TOKENIZER_FILE), ActionTokenizer.load(folder / STATE_TOKENIZER_FILE)
