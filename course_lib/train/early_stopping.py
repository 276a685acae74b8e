"""Early stopping: keep the best validation loss, and stop after ``patience`` evaluations without a better one.

The training loss alone cannot tell memorising from learning; the validation loss can, and the
checkpoint linked as ``best`` is the one with the lowest, not merely the last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from course_lib.train.config import TrainConfig


@dataclass
class EarlyStopping:
    """Remembers the best validation loss and says when ``patience`` evaluations brought nothing better."""

    patience: int = 3
    min_delta: float = 0.0
    best_loss: float = math.inf
    best_step: int | None = None
    evals_without_improvement: int = 0
    history: list[tuple[int, float]] = field(default_factory=list)

    def update(self, step: int, val_loss: float) -> bool:
        """Record one evaluation; return True when this one is the new best."""
        self.history.append((step, val_loss))
        if val_loss < self.best_loss - self.min_delta:
            self.best_loss, self.best_step, self.evals_without_improvement = val_loss, step, 0
            return True
        self.evals_without_improvement += 1
        return False

    @property
    def should_stop(self) -> bool:
        return self.evals_without_improvement >= self.patience


def stopped_early(stopper: EarlyStopping, step: int, config: TrainConfig) -> bool:
    """Patience ran out *before* the last step; at the last step the run simply finished."""
    return stopper.should_stop and step < config.steps


def early_stop_message(stopper: EarlyStopping, config: TrainConfig) -> str:
    return f"No better validation loss for {config.patience} evaluations; best at step {stopper.best_step}."
