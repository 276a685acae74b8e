"""The sanity run: a few minutes of training before a long run, to answer three questions.

Does the loss fall, are the gradients finite, does the data loader keep up? Nothing is kept: the
run goes to a scratch folder next to ``output_dir`` and is deleted.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from course_lib.train.config import TrainConfig
from course_lib.train.loop import Run


@dataclass
class SanityReport:
    """Three questions worth answering in minutes before spending an hour."""

    first_loss: float
    last_loss: float
    loss_falls: bool
    gradients_finite: bool
    data_wait_fraction: float
    """Share of step time spent waiting for data; above ~0.3 the loader is the bottleneck."""
    steps_per_s: float

    @property
    def ok(self) -> bool:
        return self.loss_falls and self.gradients_finite and self.data_wait_fraction < 0.3


def sanity_run(config: TrainConfig, steps: int = 200) -> SanityReport:
    """Train ``steps`` steps in a scratch folder: does the loss fall, are gradients finite, is data fast?

    Nothing is written to ``config.output_dir``: the run goes to ``<output_dir>.sanity`` and is deleted.
    """
    scratch = Path(str(config.output_dir) + ".sanity")
    shutil.rmtree(scratch, ignore_errors=True)
    run = Run(replace(config, output_dir=scratch, steps=max(steps, 1), warmup_steps=min(config.warmup_steps, steps // 10)))
    losses, finite, data_s, start = [], True, 0.0, time.perf_counter()
    try:
        for _ in range(steps):
            loss, _, grad_norm, waited = run.train_step()
            losses.append(loss)
            finite &= math.isfinite(grad_norm) and math.isfinite(loss)
            data_s += waited
    finally:
        run.close()
        shutil.rmtree(scratch, ignore_errors=True)
    total = time.perf_counter() - start
    window = max(1, len(losses) // 10)
    first, last = float(np.mean(losses[:window])), float(np.mean(losses[-window:]))
    return SanityReport(first_loss=first, last_loss=last, loss_falls=last < first, gradients_finite=finite,
                        data_wait_fraction=data_s / total, steps_per_s=steps / total)
