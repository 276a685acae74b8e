"""A distance-aware term for number tokens: cross-entropy alone does not know that bin 101 is near bin 100.

A number written as one of 256 bin tokens is learnt by cross-entropy as a 256-way choice: predicting bin 180
for a true 100 costs the same as predicting 101. Early in training, when the model cannot yet pin the bin,
that gives it no hint which *way* to move, and on a CPU budget a vision tower trained from scratch never
leaves the dataset's average answer. The expected bin under the model's distribution over the number tokens
is differentiable and says exactly that; its L1 distance to the true bin (as a fraction of the range) is added
to the cross-entropy. Decoding is unchanged: the answer is still the most likely token. (Deep EXpectation,
Rothe et al. 2015, regresses age this way from age-bin probabilities.)
"""

from __future__ import annotations

import torch

from course_lib.vla.prompt import IGNORE_INDEX


def expected_bin_l1(logits: torch.Tensor, labels: torch.Tensor, token_range: tuple[int, int]) -> torch.Tensor:
    """Mean |E[bin] - true bin| / n_bins over the labelled positions whose label is a number token (0 if none).

    ``logits`` (B, L, V) and ``labels`` (B, L) as the model's forward takes them (a label at position t is
    predicted from position t - 1). Bin ``b`` is token ``last - b``: the course's number tokens count down.
    """
    first, last = token_range
    shifted_logits, shifted_labels = logits[:, :-1], labels[:, 1:]
    is_number = (shifted_labels >= first) & (shifted_labels <= last) & (shifted_labels != IGNORE_INDEX)
    if not is_number.any():
        return logits.new_zeros(())
    n_bins = last - first + 1
    probabilities = shifted_logits[is_number][:, first:last + 1].float().softmax(dim=-1)  # token order: bin n-1 .. 0
    bins = torch.arange(n_bins - 1, -1, -1, dtype=probabilities.dtype, device=probabilities.device)
    expected = probabilities @ bins
    true_bins = (last - shifted_labels[is_number]).to(probabilities.dtype)
    return ((expected - true_bins).abs() / n_bins).mean()
