"""What both VLM stages share (the OpenVLA recipe's, :mod:`course_lib.vla.vlm`, and SmolVLM's,
:mod:`course_lib.smolvla.vlm`): the schedule of a run on rendered scenes and the loop that drives it. What differs
between them is the model and its losses, not how a run draws scenes, advances, measures, saves and stops."""

from __future__ import annotations

import logging
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from course_lib.checks import require_at_least

log = logging.getLogger(__name__)


@dataclass
class RenderStageSchedule:
    """How long a stage trains, how fast, on how many rendered scenes, and how often it is measured."""

    output_dir: Path
    steps: int = 6000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 200
    final_lr_fraction: float = 0.05
    grad_clip_norm: float = 1.0
    seeing_weight: float = 10.0
    """Weight of the tower's own localisation loss (:mod:`course_lib.vla.seeing`); 0 trains on answers only.
    At 1 the answers' gradients drowned it: 100 mm at step 500, where the tower trained alone was at 60 mm."""
    tower_steps: int = 0
    """Steps at the start in which only the tower, its projector and the seeing head learn, on the seeing loss
    alone and without image shifts (no language-model pass, about three times cheaper): see first, then talk,
    as SigLIP is trained before any language model reads it. 0 trains everything together from the start."""
    scene_passes: int = 4
    """Times each rendered scene is used on average (with a ±4 px shift each time): 6000 steps of 32 at 4
    passes draw 48 shards, 48,000 different scenes."""
    eval_every: int = 500
    eval_scenes: int = 300
    max_minutes: float | None = None
    seed: int = 0
    threads: int | None = None
    render_cache: Path | None = None
    """Where rendered shards are cached (``None``: ``<output_dir>/../render_cache``)."""

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        self.render_cache = None if self.render_cache is None else Path(self.render_cache)
        require_at_least(self, ("steps", "batch_size", "scene_passes", "eval_every", "eval_scenes"))
        if not 0 <= self.tower_steps < self.steps:
            raise ValueError(f"tower_steps must be at least 0 and below steps={self.steps}, got {self.tower_steps}.")
        if self.tower_steps and not self.seeing_weight:
            raise ValueError("tower_steps trains the tower on the seeing loss, which seeing_weight=0 turns off; "
                             "set seeing_weight above 0 or tower_steps=0.")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}.")

    @property
    def cache(self) -> Path:
        return self.render_cache or self.output_dir.parent / "render_cache"

    def shard_for_step(self, step: int) -> int:
        """Which training shard step ``step`` draws from: a new shard every SHARD_SIZE * passes / batch steps."""
        from course_lib.vla.renders import SHARD_SIZE

        return step * self.batch_size // (SHARD_SIZE * self.scene_passes)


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
