"""Train a small LLaVA-style VLA the OpenVLA way: pretrain a base, then fine-tune it with LoRA.

One loop, four regimes, so the comparison the course makes is fair (same data pipeline, same
validation, same stopping rule):

* ``pretrain`` — build a fresh base and train every weight on the pretraining tasks (one
  instruction per cube colour). Its tokenizers take the statistics of these frames.
* ``scratch`` — the same fresh architecture trained only on the few held-out demonstrations:
  the baseline that shows what pretraining bought.
* ``full`` — load ``base_dir`` and train every weight on the new demonstrations.
* ``lora`` — load ``base_dir``, add LoRA adapters and train only them.

``full`` and ``lora`` **reuse the base's tokenizers**: the new demonstrations are encoded with the
statistics the base learned its tokens with (a token must keep meaning the same joint angle).
Values outside that range are clipped, and the count is reported.

Around the loop, the course's habits (see :mod:`course_lib.train`): an episode-level validation
split stratified by task, a validation loss every ``eval_every`` steps, early stopping, the best
model kept in ``best/`` and the latest in ``last/``, resume after an interruption (weights,
optimizer and step), a refusal to resume with a different config, and a clean stop when the loss
turns NaN or when a notebook's time budget (``max_minutes``) runs out.

Command line::

    python -m course_lib.vla.train --regime pretrain --datasets workspace/datasets/so100_sim_vla_pretrain_workshop \\
        --output-dir workspace/checkpoints/my_base --steps 5000 --lr 5e-4 --threads 1
    python -m course_lib.vla.train --regime lora --datasets workspace/datasets/so100_sim_vla_green_n25_workshop \\
        --base-dir data/vla_base --output-dir workspace/checkpoints/my_lora --steps 1000 --lr 1e-3

(``python -m course_lib.vla.study`` runs the course's own runs with these settings.)
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from pathlib import Path

from course_lib import cli
from course_lib.vla.base import IMAGE_WIDTH_HELP, BaseModelConfig
from course_lib.vla.lora import LoraSettings
from course_lib.vla.oft import HEADS
from course_lib.vla.run import Run
from course_lib.vla.train_config import REGIMES, VLATrainConfig, VLATrainResult

# The names this module held before the run and its settings moved out, importable from here as before.
from course_lib.vla.augment import random_shift  # noqa: E402,F401
from course_lib.vla.run import keep_frozen_norms_still  # noqa: E402,F401
from course_lib.vla.train_config import Regime, learning_rate  # noqa: E402,F401

log = logging.getLogger(__name__)


# ── The loop ────────────────────────────────────────────────────────────────────────────────


def nan_message(step: int, config: VLATrainConfig) -> str:
    return (f"The loss became NaN/inf at step {step + 1}; training stopped and the last checkpoint "
            f"({config.output_dir / 'last'}) was kept. Lower the learning rate (now {config.lr:g}, try "
            f"{config.lr / 3:g}) and train again in a new --output-dir.")


def train_vla(config: VLATrainConfig, progress: bool = True) -> VLATrainResult:
    """Train, validate every ``eval_every`` steps, keep the best model, stop early or on time.

    Calling it again with the same config continues from ``output_dir/last``.
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    run = Run(config, progress)
    deadline = None if config.max_minutes is None else start + 60 * config.max_minutes
    stop_reason, message, step_times = "finished", "", []
    if run.stopper.should_stop and run.step < config.steps:  # a rerun of a run that had already stopped
        return run.result("early_stopping", 0.0, step_times, "This run had already stopped early.")
    if run.clipped > 0.05:
        log.warning("%.1f %% of the training values lie outside the tokenizers' range and are clipped.",
                    100 * run.clipped)
    bar = tqdm(total=config.steps, initial=run.step, desc=f"{config.regime}", disable=not progress)
    while run.step < config.steps:
        step_start = time.perf_counter()
        loss = run.train_step()
        if not math.isfinite(loss):
            stop_reason, message = "nan_loss", nan_message(run.step, config)
            log.error(message)
            break
        step_times.append(time.perf_counter() - step_start)
        run.train_losses.append((run.step, loss))
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}", best_val=f"{run.stopper.best_loss:.3f}",
                        **({"where_mm": f"{run.val_where_mm[-1][1]:.0f}"} if run.val_where_mm else {}))
        out_of_time = deadline is not None and time.perf_counter() > deadline
        if run.step % config.eval_every == 0 or run.step == config.steps or out_of_time:
            run.evaluate_and_checkpoint()
            if run.stopper.should_stop and run.step < config.steps:
                stop_reason = "early_stopping"
                message = f"No better validation loss for {config.patience} evaluations; best at step {run.stopper.best_step}."
                break
        if out_of_time:
            stop_reason = "time_budget"
            message = f"Stopped after {config.max_minutes:g} min; run again with the same settings to continue."
            break
    bar.close()
    return run.result(stop_reason, time.perf_counter() - start, step_times, message)


# ── Command line ────────────────────────────────────────────────────────────────────────────


def parse_args(argv: list[str] | None = None) -> VLATrainConfig:
    parser = cli.parser("Pretrain or fine-tune the course's small VLA on local LeRobot datasets.",
                        prog="python -m course_lib.vla.train")
    parser.add_argument("--regime", choices=REGIMES, required=True)
    parser.add_argument("--datasets", type=Path, nargs="+", required=True, help="LeRobot dataset folders")
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--base-dir", type=Path, help="the pretrained base, for --regime full or lora")
    parser.add_argument("--init-dir", type=Path, help="--regime pretrain: start from this VLM-stage checkpoint")
    parser.add_argument("--cache-dir", type=Path, help="where decoded frames are cached")
    parser.add_argument("--tiny", action="store_true", help="the tiny test architecture (BaseModelConfig.tiny())")
    parser.add_argument("--vision-tower", choices=["resnet", "vit"], default="resnet", help="a fresh model's tower")
    parser.add_argument("--image-width", type=cli.at_least(1), help=IMAGE_WIDTH_HELP)
    parser.add_argument("--no-augment", action="store_true", help="no random image shifts")
    parser.add_argument("--look-first", action="store_true", default=None,
                        help="--head oft: the model says where the named cube is, the head reads that place")
    parser.add_argument("--lora-r", type=cli.at_least(1), help=f"LoRA rank (default {LoraSettings.r})")
    parser.add_argument("--lora-targets", choices=["attention", "all-linear"], help="layers that get adapters")
    parser.add_argument("--camera", help="camera the model sees (default front)")
    parser.add_argument("--head", choices=HEADS, help="tokens (OpenVLA) or oft (OpenVLA-OFT's parallel L1 head)")
    positive, counts = cli.at_least(1), cli.at_least(0)
    for name, kind in (("steps", positive), ("batch-size", positive), ("chunk-size", positive), ("lr", float),
                       ("state-dropout", float),
                       ("weight-decay", float), ("warmup-steps", counts), ("eval-every", positive),
                       ("patience", positive), ("max-minutes", float), ("seed", int), ("threads", positive),
                       ("question-weight", float), ("look-first-noise-mm", float)):
        parser.add_argument(f"--{name}", type=kind)
    args = vars(parser.parse_args(argv))
    del args["traceback"]  # cli.run handles it
    tower = args.pop("vision_tower")
    model = BaseModelConfig.tiny(tower) if args.pop("tiny") else BaseModelConfig(vision_tower=tower)
    model = replace(model, image_width=args.pop("image_width"))
    augment = not args.pop("no_augment")
    lora_options = {name: args.pop(f"lora_{name}") for name in ("r", "targets")}
    lora = replace(LoraSettings(), **{name: value for name, value in lora_options.items() if value is not None})
    overrides = {name: value for name, value in args.items() if value is not None}
    overrides["dataset_roots"] = overrides.pop("datasets")
    return VLATrainConfig(model=model, augment=augment, lora=lora, **overrides)


def _main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("course_lib").setLevel(logging.INFO)
    result = train_vla(parse_args(argv))
    print(result)
    return 1 if result.stop_reason == "nan_loss" else 0


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.vla.train --regime ... --datasets ... --output-dir ...``; errors print one line."""
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
