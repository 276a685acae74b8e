"""The training loop: :class:`Run` holds one run's LeRobot objects, :func:`train` drives it.

A validation loss every ``eval_every`` steps, a checkpoint after each, early stopping, a warning
on a gradient spike, a stop (keeping the last good checkpoint) when the loss turns NaN, and
TensorBoard (or W&B) logs; only the main process of an Accelerate launch logs and writes.
"""

from __future__ import annotations

import json
import logging
import math
import statistics
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from course_lib.train.checkpoints import (
    BEST_CHECKPOINT_LINK,
    COURSE_CONFIG_FILE,
    check_same_config,
    checkpoints_dir,
    link,
    load_progress,
    load_weights,
    prune_checkpoints,
    save_progress,
)
from course_lib.train.config import TrainConfig
from course_lib.train.data import (
    check_base_matches_dataset,
    check_inputs_vary,
    check_split,
    endless,
    episode_dataset,
    images_to_float,
    load_or_make_split,
    select_input_features,
    spread_subset,
    training_transforms,
    unread_videos,
)
from course_lib.train.early_stopping import EarlyStopping, early_stop_message, stopped_early
from course_lib.train.policy import make_accelerator, pipeline_config, policy_config_for, wrap_with_peft

if TYPE_CHECKING:
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.logging_utils import MetricsTracker


# LeRobot and torch are imported inside the functions that use them: importing them takes 10-15 s,
# which `python -m course_lib.train --help` or a mistyped option should not wait for.
log = logging.getLogger(__name__)
GRAD_SPIKE_FACTOR = 10.0
"""A gradient norm this many times the median of the last ``GRAD_NORM_WINDOW`` steps is worth a warning.

Not a fixed threshold: ACT trained from scratch at lr 1e-4 has norms (before clipping) of ≈ 500 at
step 1 and still 10-25 after 300 steps while its loss falls steadily, so clipping at 10 is active
nearly every step, and harmless (Adam's step barely depends on the gradient's scale). What signals
trouble is a sudden jump compared with the run's own recent norms."""
GRAD_NORM_WINDOW = 100


@dataclass
class TrainResult:
    """What a run produced: where the best model is, and the curves to look at."""

    output_dir: Path
    best_checkpoint: Path | None
    best_step: int | None
    best_val_loss: float
    final_step: int
    stop_reason: str
    """``"finished"``, ``"early_stopping"``, ``"paused"`` (``max_steps_this_run``) or ``"nan_loss"``."""
    train_losses: list[tuple[int, float]]
    """(step, action loss): the part of the training loss that the validation loss also measures."""
    val_losses: list[tuple[int, float]]
    wall_s: float
    message: str = ""
    trainable_params: int = 0
    """Parameters the optimizer updates: all of them, or only the adapters with ``peft``."""
    total_params: int = 0

    def __str__(self) -> str:
        best = "no checkpoint"
        if self.best_step is not None:
            best = f"best step {self.best_step} (validation loss {self.best_val_loss:.4f})"
        return (f"{self.stop_reason} at step {self.final_step} after {self.wall_s / 60:.1f} min; {best}; "
                f"{self.trainable_params:,} of {self.total_params:,} parameters trained; "
                f"kept: {self.best_checkpoint}" + (f"\n{self.message}" if self.message else ""))


def validation_loss(policy, loader, preprocessor, camera_keys: list[str], accelerator) -> float:
    """Mean loss on held-out episodes, computed the way ``lerobot-train`` does (eval mode, no grad)."""
    import torch

    policy.eval()
    losses = []
    # Diffusion and flow-matching losses draw noise and times: the same draws at every evaluation, so
    # that early stopping compares models, not dice. fork_rng leaves the training's random stream as it was.
    with torch.random.fork_rng(), torch.no_grad(), accelerator.autocast():
        torch.manual_seed(0)
        for batch in loader:
            loss, _ = policy.forward(preprocessor(images_to_float(batch, camera_keys)))
            losses.append(loss.item())
    policy.train()
    mean = torch.tensor(float(np.mean(losses)), device=accelerator.device)
    return accelerator.reduce(mean, reduction="mean").item()


def _tracker(config: TrainConfig, dataset: LeRobotDataset, step: int, accelerator) -> MetricsTracker:
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    meters = {
        "loss": AverageMeter("loss", ":.3f", reduction="mean"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f", reduction="max"),
        "dataloading_s": AverageMeter("data_s", ":.3f", reduction="max"),
    }
    return MetricsTracker(config.batch_size, dataset.num_frames, dataset.num_episodes, meters,
                          initial_step=step, accelerator=accelerator)


def gradient_spike(grad_norm: float, recent: deque[float]) -> float | None:
    """The recent median when ``grad_norm`` is a spike above it (see ``GRAD_SPIKE_FACTOR``), else None.

    Needs a fifth of the window as history: the first steps' norms fall fast and are no baseline.
    """
    if len(recent) < recent.maxlen // 5:
        return None
    median = statistics.median(recent)
    return median if 0 < median and grad_norm > GRAD_SPIKE_FACTOR * median else None


class Run:
    """The state of one training run: the LeRobot objects plus our bookkeeping.

    :func:`train` and :func:`sanity_run` drive it; it is a class only so that the pieces built once
    (policy, loaders, logger) are not passed around a dozen functions.
    """

    def __init__(self, config: TrainConfig):
        import torch
        from lerobot.utils.constants import LAST_CHECKPOINT_LINK
        from lerobot.utils.random_utils import set_seed

        self.config = config
        if config.threads:
            torch.set_num_threads(config.threads)
        self.accelerator = make_accelerator(config)
        set_seed(config.seed, accelerator=self.accelerator)
        self.is_main = self.accelerator.is_main_process
        self.ckpt_dir = checkpoints_dir(config.output_dir)
        self.resuming = (self.ckpt_dir / LAST_CHECKPOINT_LINK).exists()
        if self.resuming:
            check_same_config(config, config.output_dir)
        full = self._load_checked_dataset()
        val_set = self._make_datasets(full)
        self._build_policy(full)
        self._start_bookkeeping()
        self._prepare_loaders(val_set)
        self.tracker = _tracker(config, self.train_set, self.step, self.accelerator)
        self.writer = self._make_writer()
        self.wandb = self._make_wandb()

    def _load_checked_dataset(self) -> LeRobotDataset:
        """The whole dataset, its episode split, and the checks that refuse what would train badly."""
        from course_lib.datasets import load_local_dataset

        config = self.config
        self.policy_config = policy_config_for(config, self.accelerator.device.type)
        full = load_local_dataset(Path(config.dataset_root), config.repo_id)
        self.split = load_or_make_split(full, config)
        check_split(self.split, full, config)
        if config.pretrained_path is not None:
            check_base_matches_dataset(self.policy_config, full)
        select_input_features(self.policy_config, full, config.features)
        check_inputs_vary(self.policy_config, full)
        self.camera_keys = full.meta.camera_keys
        self.lerobot_config = pipeline_config(config, self.policy_config, self.split.train)
        return full

    def _make_datasets(self, full: LeRobotDataset) -> torch.utils.data.Dataset:
        """The training episodes (``self.train_set``); returns the validation frames."""
        from lerobot.datasets.factory import resolve_delta_timestamps

        delta_timestamps = resolve_delta_timestamps(self.policy_config, full.meta)
        skip = unread_videos(self.policy_config, full)
        self.train_set = episode_dataset(self.config, self.split.train, delta_timestamps, skip,
                                         training_transforms(self.lerobot_config))
        return spread_subset(episode_dataset(self.config, self.split.val, delta_timestamps, skip),
                             self.config.max_val_frames)

    def _build_policy(self, full: LeRobotDataset) -> None:
        """The policy (with PEFT adapters if asked for), its normalising processors, optimizer and scheduler."""
        from lerobot.optim.factory import make_optimizer_and_scheduler
        from lerobot.policies import make_policy, make_pre_post_processors

        from course_lib.smolvla.backbone import full_precision_on_cpu

        self.policy = full_precision_on_cpu(make_policy(self.policy_config, ds_meta=full.meta))
        if self.config.peft is not None:  # as lerobot-train does with --peft.*
            self.policy = wrap_with_peft(self.policy, self.lerobot_config.peft)
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            self.policy_config, dataset_stats=full.meta.stats)
        self.optimizer, self.scheduler = make_optimizer_and_scheduler(self.lerobot_config, self.policy)
        self.trainable_params = sum(p.numel() for p in self.policy.parameters() if p.requires_grad)
        self.total_params = sum(p.numel() for p in self.policy.parameters())

    def _start_bookkeeping(self) -> None:
        """Step 0 and empty curves, or, when resuming, the state of ``checkpoints/last``."""
        from lerobot.common.train_utils import load_training_state
        from lerobot.utils.constants import LAST_CHECKPOINT_LINK, PRETRAINED_MODEL_DIR

        self.step = 0
        self.recent_grad_norms: deque[float] = deque(maxlen=GRAD_NORM_WINDOW)
        self.quiet_until = 0  # at most one gradient-spike warning per evaluation window
        self.stopper = EarlyStopping(patience=self.config.patience)
        self.train_losses: list[tuple[int, float]] = []
        if self.resuming:
            last = (self.ckpt_dir / LAST_CHECKPOINT_LINK).resolve()
            self.step, self.optimizer, self.scheduler = load_training_state(last, self.optimizer, self.scheduler)
            load_weights(self.policy, last / PRETRAINED_MODEL_DIR)
            self.stopper, self.train_losses = load_progress(last)

    def _prepare_loaders(self, val_set: torch.utils.data.Dataset) -> None:
        """Episode-aware shuffled batches (continuing at ``self.step``), handed to Accelerate with the model."""
        import torch
        from lerobot.datasets import EpisodeAwareSampler, compute_sampler_state

        config = self.config
        sampler = EpisodeAwareSampler(
            self.train_set.meta.episodes["dataset_from_index"], self.train_set.meta.episodes["dataset_to_index"],
            episode_indices_to_use=self.train_set.episodes,
            drop_n_last_frames=getattr(self.policy_config, "drop_n_last_frames", 0),
            shuffle=True, seed=config.seed, absolute_to_relative_idx=self.train_set.absolute_to_relative_idx,
        )
        if self.step:
            sampler.load_state_dict(compute_sampler_state(
                self.step, len(sampler), config.batch_size, self.accelerator.num_processes))
        pin = self.accelerator.device.type == "cuda"
        train_loader = torch.utils.data.DataLoader(
            self.train_set, batch_size=config.batch_size, sampler=sampler, num_workers=config.num_workers,
            pin_memory=pin)
        val_loader = torch.utils.data.DataLoader(
            val_set, batch_size=config.batch_size, shuffle=False, num_workers=config.num_workers, pin_memory=pin)
        self.policy, self.optimizer, train_loader, self.scheduler, self.val_loader = self.accelerator.prepare(
            self.policy, self.optimizer, train_loader, self.scheduler, val_loader)
        self.batches = endless(train_loader)

    def _make_writer(self):
        if not self.is_main:
            return None
        from torch.utils.tensorboard import SummaryWriter

        Path(self.config.output_dir).mkdir(parents=True, exist_ok=True)
        (Path(self.config.output_dir) / COURSE_CONFIG_FILE).write_text(json.dumps(self.config.to_json(), indent=2))
        return SummaryWriter(str(Path(self.config.output_dir) / "tensorboard"), purge_step=self.step or None)

    def _make_wandb(self):
        if not (self.config.wandb and self.is_main):
            return None
        from lerobot.common.wandb_utils import WandBLogger

        return WandBLogger(self.lerobot_config)

    def log(self, values: dict[str, float], mode: str = "train") -> None:
        if self.writer is not None:
            for name, value in values.items():
                self.writer.add_scalar(f"{mode}/{name}", value, self.step)
        if self.wandb is not None:
            self.wandb.log_dict(values, self.step, mode=mode)

    def train_step(self) -> tuple[float, float, float, float]:
        """One LeRobot ``update_policy`` step.

        Returns (loss, action loss, grad norm, seconds waiting for data). The *action loss* is what
        the validation loss measures: for ACT the training loss also holds the VAE's KL term
        (× ``kl_weight``), which inference does not use, so only ``l1_loss`` compares with validation.
        """
        from lerobot.scripts.lerobot_train import update_policy  # looked up per call: tests replace it

        start = time.perf_counter()
        batch = self.preprocessor(images_to_float(next(self.batches), self.camera_keys))
        data_s = time.perf_counter() - start
        self.tracker, outputs = update_policy(self.tracker, self.policy, batch, self.optimizer,
                                              self.config.grad_clip_norm, accelerator=self.accelerator,
                                              lr_scheduler=self.scheduler)
        self.tracker.step()
        self.step += 1
        loss, grad_norm = self.tracker.loss.val, self.tracker.grad_norm.val
        action_loss = float((outputs or {}).get("l1_loss", loss))
        self.log({"loss": loss, "action_loss": action_loss, "grad_norm": grad_norm, "lr": self.tracker.lr.val})
        self.warn_on_gradient_spike(grad_norm)
        return loss, action_loss, grad_norm, data_s

    def warn_on_gradient_spike(self, grad_norm: float) -> None:
        """Warn (at most once per evaluation window) when the gradient norm jumps far above its recent level."""
        median = gradient_spike(grad_norm, self.recent_grad_norms)
        self.recent_grad_norms.append(grad_norm)
        if median is not None and self.is_main and self.step >= self.quiet_until:
            log.warning("step %d: gradient norm %.1f is %.0f× the recent median %.1f (clipped to %g). A single "
                        "spike is harmless; if the loss jumps or keeps rising afterwards, lower the lr (now %g).",
                        self.step, grad_norm, grad_norm / median, median, self.config.grad_clip_norm,
                        self.config.lr)
            self.quiet_until = self.step + self.config.eval_every

    def evaluate_and_checkpoint(self) -> None:
        """Validation loss, then a LeRobot checkpoint; ``best`` follows the lowest validation loss."""
        val_loss = validation_loss(self.policy, self.val_loader, self.preprocessor, self.camera_keys,
                                   self.accelerator)
        improved = self.stopper.update(self.step, val_loss)
        self.log({"loss": val_loss}, mode="val")
        self.checkpoint(is_best=improved)

    def checkpoint(self, is_best: bool = False) -> None:
        """Write ``checkpoints/<step>`` in LeRobot's layout plus our early-stopping state; link ``last``."""
        from lerobot.common.train_utils import get_step_checkpoint_dir, save_checkpoint
        from lerobot.utils.constants import LAST_CHECKPOINT_LINK

        if self.is_main:
            folder = get_step_checkpoint_dir(Path(self.config.output_dir), self.config.steps, self.step)
            save_checkpoint(folder, self.step, self.lerobot_config, self.accelerator.unwrap_model(self.policy),
                            self.optimizer, self.scheduler, self.preprocessor, self.postprocessor,
                            num_processes=self.accelerator.num_processes, batch_size=self.config.batch_size)
            save_progress(folder, self.stopper, self.train_losses)
            link(folder, LAST_CHECKPOINT_LINK)
            if is_best:
                link(folder, BEST_CHECKPOINT_LINK)
            prune_checkpoints(self.ckpt_dir)
        self.accelerator.wait_for_everyone()

    def result(self, stop_reason: str, wall_s: float, message: str = "") -> TrainResult:
        best = self.ckpt_dir / BEST_CHECKPOINT_LINK
        return TrainResult(
            output_dir=Path(self.config.output_dir), best_checkpoint=best if best.exists() else None,
            best_step=self.stopper.best_step, best_val_loss=self.stopper.best_loss, final_step=self.step,
            stop_reason=stop_reason, train_losses=list(self.train_losses), val_losses=list(self.stopper.history),
            wall_s=wall_s, message=message, trainable_params=self.trainable_params, total_params=self.total_params,
        )

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.accelerator.end_training()


def nan_message(step: int, config: TrainConfig) -> str:
    return (f"The loss became NaN/inf at step {step}; training stopped and the last good checkpoint "
            f"was kept. Lower the learning rate (now {config.lr:g}) or check the dataset for NaNs "
            "(course_lib.datasets.validate_episodes).")


def train(config: TrainConfig, on_step: Callable[[int, float], None] | None = None) -> TrainResult:
    """Train, validate every ``eval_every`` steps, stop early, and return where the best model is.

    Calling it again with the same config after an interruption resumes from ``checkpoints/last``.
    ``on_step(step, loss)`` is called after each optimizer step, before any evaluation (the
    benchmark times steps with it).
    """
    from tqdm.auto import tqdm

    run = Run(config)
    start, stop_reason, message = time.perf_counter(), "finished", ""
    if stopped_early(run.stopper, run.step, config):  # a rerun of a run that already stopped
        run.close()
        return run.result("early_stopping", 0.0, early_stop_message(run.stopper, config))
    budget = config.steps if config.max_steps_this_run is None else min(config.steps, run.step + config.max_steps_this_run)
    progress = tqdm(total=config.steps, initial=run.step, desc="train", disable=not run.is_main)
    while run.step < budget:
        loss, action_loss, _, _ = run.train_step()
        if not math.isfinite(loss):
            stop_reason, message = "nan_loss", nan_message(run.step, config)
            log.error(message)
            break
        run.train_losses.append((run.step, action_loss))
        progress.update(1)
        progress.set_postfix(loss=f"{loss:.3f}", best_val=f"{run.stopper.best_loss:.3f}")
        if on_step is not None:
            on_step(run.step, loss)
        if run.step % config.eval_every == 0 or run.step == config.steps:
            run.evaluate_and_checkpoint()
            if stopped_early(run.stopper, run.step, config):
                stop_reason, message = "early_stopping", early_stop_message(run.stopper, config)
                break
    else:
        if run.step < config.steps:
            stop_reason = "paused"
            if run.step % config.eval_every:  # not already saved by the evaluation
                run.checkpoint()
    progress.close()
    run.close()
    return run.result(stop_reason, time.perf_counter() - start, message)
