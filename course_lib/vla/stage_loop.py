"""The loop both VLM stages share (the OpenVLA recipe's, :mod:`course_lib.vla.vlm`, and SmolVLM's,
:mod:`course_lib.smolvla.vlm`): what differs between them is the model and its losses, not how a run advances,
measures, saves and stops."""

from __future__ import annotations

import logging
import math
import statistics
import time

log = logging.getLogger(__name__)


def drive_stage(run, config, description: str, progress: bool, start: float) -> tuple[str, float]:
    """The loop of a VLM stage (this one and SmolVLM's, :mod:`course_lib.smolvla.vlm`): a step at a time, a
    measurement every ``eval_every`` steps, at the end and when ``max_minutes`` runs out; a non-finite loss stops
    it. ``run`` has ``step``, ``train_step()`` and ``evaluate_and_save(loss)``. Returns why it stopped and the
    median step time (ms)."""
    from tqdm.auto import tqdm

    deadline = None if config.max_minutes is None else start + 60 * config.max_minutes
    step_times, stop_reason, loss = [], "finished", math.nan
    bar = tqdm(total=config.steps, initial=run.step, desc=description, disable=not progress)
    while run.step < config.steps:
        began = time.perf_counter()
        loss = run.train_step()
        if not math.isfinite(loss):
            stop_reason = "nan_loss"
            break
        step_times.append(time.perf_counter() - began)
        bar.update(1)
        out_of_time = deadline is not None and time.perf_counter() > deadline
        if run.step % config.eval_every == 0 or run.step == config.steps or out_of_time:
            report = run.evaluate_and_save(loss)
            bar.set_postfix(loss=f"{loss:.3f}", where_mm=f"{report.get('where_mm_mean', math.nan):.1f}",
                            seeing_mm=f"{report.get('seeing_mm_mean', math.nan):.1f}")
            log.info("step %d: %s", run.step, {k: v for k, v in report.items() if not k.endswith(("_colour", "_target"))})
        if out_of_time:
            stop_reason = "time_budget"
            break
    bar.close()
    return stop_reason, 1000 * statistics.median(step_times) if step_times else math.nan
