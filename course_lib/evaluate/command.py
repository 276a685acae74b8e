"""``python -m course_lib.evaluate``: the success rate of a trained policy, from the shell.

``python -m course_lib.evaluate <run> [--episodes N] [--videos K --videos-dir D]`` prints the success rate on
the standard seeded scenes; ``--policy <run|expert|random> --suite <standard|spatial|grounding|language|visual|…>``
runs a named suite and also counts why episodes failed (``failures_<mode>=`` lines). Both run the episodes
through :mod:`course_lib.rollout`, the course's one rollout engine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from course_lib import cli
from course_lib.evaluate.checkpoints import is_vla_run, resolve_checkpoint
from course_lib.evaluate.failures import count_failures
from course_lib.evaluate.language import read_instructions
from course_lib.evaluate.success_rate import evaluate
from course_lib.evaluate.suites import suite_policy
from course_lib.scenes import DEFAULT_START_SEED, SUITES, read_positions, suite_scenes


def _parser():
    parser = cli.parser("Success rate of a trained policy in the SO-100 simulator; with --suite, also why "
                        "episodes fail.", prog="python -m course_lib.evaluate")
    parser.add_argument("checkpoint", type=Path, nargs="?",
                        help="run folder (course_lib.train or lerobot-train), checkpoint folder or pretrained_model")
    parser.add_argument("--episodes", type=cli.at_least(1), default=100)
    parser.add_argument("--start-seed", type=int, default=DEFAULT_START_SEED)
    parser.add_argument("--cube-color", default="red")
    parser.add_argument("--videos-dir", type=Path)
    parser.add_argument("--videos", type=cli.at_least(0), default=0)
    parser.add_argument("--threads", type=cli.at_least(1))
    parser.add_argument("--n-action-steps", type=cli.at_least(1),
                        help="actions run per predicted chunk (default: as trained)")
    parser.add_argument("--temporal-ensemble", type=float, metavar="COEFF",
                        help="ACT: a new chunk every step, overlapping chunks averaged (ACT's paper: 0.01)")
    parser.add_argument("--policy", help="with a suite: a checkpoint folder, 'expert' or 'random' (seeded)")
    parser.add_argument("--suite", choices=SUITES, help="run a named suite and count failures by mode")
    parser.add_argument("--positions", type=Path, help="spatial suite: a file with one 'x y' (metres) per line")
    parser.add_argument("--instructions", type=Path, help="language suite: a file with one instruction per line")
    parser.add_argument("--episode-length", type=cli.at_least(1), default=300, help="control steps per episode")
    parser.add_argument("--episodes-file", type=Path,
                        help="with a suite: also write every episode's outcome (scene, success, failure) as JSON here")
    parser.add_argument("--base-dir", type=Path,
                        help="a LoRA run's base, where it is now (default: where the run recorded it)")
    return parser


def _main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.suite or args.policy:
        return _run_suite(args)
    if args.episodes_file is not None:
        raise ValueError("--episodes-file records the episodes of a suite run: add --suite standard (or another suite)")
    if args.checkpoint is None:
        raise ValueError("name a checkpoint to evaluate, or a suite: --policy <checkpoint|expert|random> --suite "
                         f"<{'|'.join(SUITES)}>")
    if not is_vla_run(args.checkpoint):
        resolve_checkpoint(args.checkpoint)  # a wrong path fails before the 10 s of imports
    result = evaluate(args.checkpoint, args.episodes, args.start_seed, args.cube_color, args.episode_length,
                      videos_dir=args.videos_dir, n_videos=args.videos, n_action_steps=args.n_action_steps,
                      temporal_ensemble=args.temporal_ensemble, base_dir=args.base_dir)
    print(result)
    for path in result.video_paths:
        print(f"video: {path}")
    print(json.dumps({"successes": sum(result.successes), "n": len(result.successes),
                      "success_rate": result.success_rate, "interval": result.interval}))
    return 0


def _run_suite(args) -> int:
    """Roll the policy out on the suite with ``course_lib.rollout`` and print ``name=value`` lines."""
    from course_lib.rollout import run_episodes, save_outcomes, summarize

    if args.checkpoint is not None and args.policy is not None:
        raise ValueError(f"name the policy once: either {args.checkpoint} or --policy {args.policy}, not both")
    policy_name = args.policy or str(args.checkpoint)
    positions = read_positions(args.positions) if args.positions else None
    instructions = read_instructions(args.instructions) if args.instructions else None
    scenes = suite_scenes(args.suite or "standard", args.episodes, args.start_seed, args.cube_color, positions,
                          instructions)
    start = time.perf_counter()
    policy = suite_policy(policy_name, scenes, args.start_seed, args.n_action_steps, args.temporal_ensemble,
                          args.base_dir)
    outcomes = run_episodes(policy, scenes,
                            episode_length=args.episode_length, progress=False)
    result = summarize(outcomes, time.perf_counter() - start)
    if args.episodes_file is not None:
        save_outcomes(outcomes, args.episodes_file)
    failures = count_failures([outcome.failure_mode for outcome in outcomes])
    lines = {"policy": policy_name, "suite": args.suite or "standard", "episodes": len(outcomes),
             "successes": sum(result.successes), "wall_s": round(result.wall_s, 1), **successes_by_variant(outcomes),
             **{f"failures_{mode}": count for mode, count in failures.items()},
             "success_rate": result.success_rate, "ci_low": round(result.interval[0], 4),
             "ci_high": round(result.interval[1], 4)}
    for name, value in lines.items():
        print(f"{name}={value}")
    return 0


def successes_by_variant(outcomes) -> dict[str, str]:
    """``variant_<name>="k/n"`` for each variant of a suite that names them (``visual``), else nothing."""
    from course_lib.evaluate.variants import ALL_SCENES, by_variant  # imports the simulator: not for --help

    if all(outcome.scene.variant is None for outcome in outcomes):
        return {}
    return {f"variant_{name}": f"{sum(result.successes)}/{len(result.successes)}"
            for name, result in by_variant(outcomes).items() if name != ALL_SCENES}


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.evaluate <run> [--episodes N] ...``; errors print one line, exit 2."""
    return cli.run(_main, argv)
