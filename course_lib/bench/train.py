"""Benchmark our training loop against ``lerobot-train`` on the same config.

``python -m course_lib.bench train [--dataset-root DIR] [--policy act] [--scale workshop] [--steps 30]``
(by default the course's single-task dataset of the ``--scale``, recorded first if missing) prints ``ours_steps_per_s``, ``lerobot_train_steps_per_s`` and ``ratio`` (ours / lerobot).

Both runs use the same dataset, train split, policy sizes, batch size, optimizer, scheduler,
``num_workers`` and torch threads. Both are timed the same way, by the wall clock between the
end of step ``--warmup`` and the end of the last step, so start-up (imports, dataset indexing,
model building) and the slow first steps are left out while each loop's own per-step work
(logging, progress bar, data loading) counts. ``lerobot-train`` runs in a subprocess through its
own ``main`` with ``update_policy`` wrapped to read the clock.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path



def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m course_lib.bench train")
    parser.add_argument("--dataset-root", type=Path, help="default: the course's red-cube dataset of --scale")
    parser.add_argument("--policy", choices=["act", "diffusion"], default="act")
    parser.add_argument("--scale", default="workshop")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args(argv)


def _cli_value(value) -> str:
    return json.dumps(list(value)) if isinstance(value, (list, tuple)) else str(value).lower() if isinstance(value, bool) else str(value)


def lerobot_train_arguments(config, train_episodes: list[int], steps: int) -> list[str]:
    """The ``lerobot-train`` flags equivalent to our ``TrainConfig`` (no checkpoints, no hub, no W&B)."""
    arguments = {
        "dataset.repo_id": config.repo_id or f"local/{Path(config.dataset_root).name}",
        "dataset.root": config.dataset_root, "dataset.episodes": train_episodes,
        "policy.type": config.policy, "policy.device": "cpu", "policy.push_to_hub": False,
        "policy.pretrained_backbone_weights": "null", **{f"policy.{k}": v for k, v in config.policy_options.items()},
        **_backbone_lr(config),
        "output_dir": config.output_dir, "steps": steps, "batch_size": config.batch_size,
        "num_workers": config.num_workers, "seed": config.seed, "log_freq": 200, "save_checkpoint": False,
        "wandb.enable": False, "use_policy_training_preset": False,
        "optimizer.type": "adamw", "optimizer.lr": config.lr, "optimizer.weight_decay": config.weight_decay,
        "optimizer.grad_clip_norm": config.grad_clip_norm,
        "scheduler.type": "cosine_decay_with_warmup", "scheduler.num_warmup_steps": config.warmup_steps,
        "scheduler.num_decay_steps": config.steps, "scheduler.peak_lr": config.lr,
        "scheduler.decay_lr": config.lr * config.final_lr_fraction,
    }
    return [f"--{name}={_cli_value(value)}" for name, value in arguments.items()]


def _backbone_lr(config) -> dict:
    """ACT's backbone learning rate as ``course_lib.train`` sets it (LeRobot's preset is lr / 10)."""
    if config.policy != "act":
        return {}
    from course_lib.train import policy_config_for

    return {"policy.optimizer_lr_backbone": policy_config_for(config, "cpu").optimizer_lr_backbone}


def time_ours(config, warmup: int) -> float:
    from course_lib.train import train

    stamps: dict[int, float] = {}
    train(config, on_step=lambda step, loss: stamps.setdefault(step, time.perf_counter()))
    return (config.steps - warmup) / (stamps[config.steps] - stamps[warmup])


# Runs ``lerobot-train``'s own ``main`` with ``update_policy`` wrapped to stamp the clock after each
# step, so that LeRobot is timed exactly like ours: wall clock between consecutive steps.
LEROBOT_TIMER = """
import json, sys, time
import lerobot.scripts.lerobot_train as lerobot_train
stamps, real_update = [], lerobot_train.update_policy
def timed_update(*args, **kwargs):
    result = real_update(*args, **kwargs)
    stamps.append(time.perf_counter())
    return result
lerobot_train.update_policy = timed_update
sys.argv = ["lerobot-train", *sys.argv[1:]]
lerobot_train.main()
print("STEP_STAMPS=" + json.dumps(stamps))
"""


def time_lerobot(arguments: list[str], threads: int, warmup: int) -> float:
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(threads)}
    done = subprocess.run([sys.executable, "-c", LEROBOT_TIMER, *arguments], capture_output=True, text=True,
                          env=environment)
    found = re.search(r"STEP_STAMPS=(\[.*\])", done.stdout)
    if done.returncode != 0 or not found:
        raise RuntimeError(f"lerobot-train failed:\n{done.stderr[-3000:]}")
    stamps = json.loads(found.group(1))
    return (len(stamps) - warmup) / (stamps[-1] - stamps[warmup - 1])


def main(argv: list[str]) -> int:
    args = _parse(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # as for the lerobot-train subprocess, before torch loads
    from course_lib.datasets import load_local_dataset
    from course_lib.train import load_or_make_split, preset

    if args.dataset_root is None:
        from course_lib.config import load_config
        from course_lib.record import ensure_demonstrations

        args.dataset_root, _ = ensure_demonstrations(replace(load_config(), scale=args.scale), colors=("red",))
    scratch = Path(tempfile.mkdtemp(prefix="bench_train_"))
    try:
        overrides = {"batch_size": args.batch_size} if args.batch_size else {}
        config = preset(args.scale, args.policy, args.dataset_root, scratch / "ours", steps=args.steps,
                        eval_every=args.steps, threads=args.threads, device="cpu", num_workers=0, **overrides)
        split = load_or_make_split(load_local_dataset(args.dataset_root), config)
        ours = time_ours(config, args.warmup)
        arguments = lerobot_train_arguments(replace(config, output_dir=scratch / "lerobot"), split.train, args.steps)
        lerobot = time_lerobot(arguments, args.threads, args.warmup)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(f"ours_steps_per_s={ours:.3f}")
    print(f"lerobot_train_steps_per_s={lerobot:.3f}")
    print(f"ratio={ours / lerobot:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
