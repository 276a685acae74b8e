"""The command line ``python -m course_lib.train``, also under ``accelerate launch``.

Options left out take the scale's preset; errors print one line and exit with status 2.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from course_lib import cli
from course_lib.config import SCALES
from course_lib.train.config import TrainConfig, preset
from course_lib.train.loop import train


def json_object(text: str) -> dict[str, Any]:
    """An argparse ``type`` for ``--policy-options``: a JSON object, or a message saying how to write one."""
    import argparse

    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not valid JSON ({error.msg}); write an object with double quotes, "
            """e.g. '{"dim_model": 64}'""") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object; write e.g. '{{\"dim_model\": 64}}'")
    return value


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    parser = cli.parser("Train an ACT or Diffusion policy on a local dataset.", prog="python -m course_lib.train")
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--policy", choices=["act", "diffusion"], default="act")
    parser.add_argument("--scale", choices=list(SCALES), default="workshop")
    parser.add_argument("--repo-id")
    parser.add_argument("--features", nargs="+", help="observation features to use (default: all)")
    parser.add_argument("--policy-options", type=json_object, default={},
                        help='JSON overrides of the policy config, e.g. \'{"dim_model": 64}\'')
    positive, counts = cli.at_least(1), cli.at_least(0)
    for name, kind in (("steps", positive), ("batch-size", positive), ("lr", float), ("warmup-steps", counts),
                       ("grad-clip-norm", float), ("eval-every", positive), ("patience", positive), ("seed", int),
                       ("num-workers", counts), ("threads", positive), ("max-steps-this-run", positive),
                       ("device", str), ("mixed-precision", str)):
        parser.add_argument(f"--{name}", type=kind)
    parser.add_argument("--wandb", action="store_true", help="also log to Weights & Biases")
    parser.add_argument("--image-transforms", action="store_true",
                        help="augment the training frames with LeRobot's image transforms")
    args = vars(parser.parse_args(argv))
    del args["traceback"]  # cli.run handles it
    fixed = {name: args.pop(name) for name in ("scale", "policy", "dataset_root", "output_dir")}
    overrides = {name: value for name, value in args.items() if value is not None}
    if overrides.get("features"):
        overrides["features"] = tuple(overrides["features"])
    return preset(fixed["scale"], fixed["policy"], fixed["dataset_root"], fixed["output_dir"], **overrides)


def _main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("course_lib").setLevel(logging.INFO)  # not the dependencies' INFO chatter (PyOpenGL…)
    result = train(parse_args(argv))
    print(f"stop_reason={result.stop_reason} final_step={result.final_step} best_step={result.best_step} "
          f"best_val_loss={result.best_val_loss:.4f} best_checkpoint={result.best_checkpoint} "
          f"wall_s={result.wall_s:.0f}")
    if result.message:
        print(result.message)
    return 1 if result.stop_reason == "nan_loss" else 0


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.train --dataset-root ... --output-dir ...``; errors print one line, exit 2."""
    return cli.run(_main, argv)
