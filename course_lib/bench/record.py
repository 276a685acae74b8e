"""Benchmark recording: the fast recorder against ``lerobot-record``, both at 480×640.

``python -m course_lib.bench record [--episodes N] [--episode-time-s S]`` prints:

- ``fast_record_rtf_480x640``: seconds of robot time recorded per wall second by
  :func:`course_lib.record.record_demonstrations` (front + wrist cameras, H.264 video encoding,
  the per-episode save included);
- ``lerobot_record_rtf_480x640``: the same for ``lerobot-record`` with the simulator plugins.
  It paces itself at the dataset's fps, so 1.0 is its ceiling; its start-up cost is measured by a
  run that records zero episodes and subtracted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from course_lib.config import CourseConfig
from course_lib.datasets import load_local_dataset
from course_lib.lerobot_cli import run_lerobot_cli
from course_lib.record import RecordConfig, lerobot_record_command, record_demonstrations
from course_lib.sim import task_for


def main(argv: list[str]) -> int:
    args = _parse(argv)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        fast = record_demonstrations(RecordConfig(root=scratch / "fast", num_episodes=args.episodes,
                                                  perturbation_rate=0.0), progress=False)
        print(f"fast_record_rtf_480x640={fast.realtime_factor:.2f}", flush=True)
        startup_s = _time_lerobot_record(scratch / "empty", 0, args.episode_time_s)
        wall_s = _time_lerobot_record(scratch / "paced", args.episodes, args.episode_time_s)
        paced = load_local_dataset(scratch / "paced")
        recorded_s = len(paced) / paced.fps
        print(f"lerobot_record_rtf_480x640={recorded_s / (wall_s - startup_s):.2f}", flush=True)
        print(f"lerobot_record_startup_s={startup_s:.1f}")
        print(f"episodes={args.episodes}")
    return 0


def _time_lerobot_record(root: Path, episodes: int, episode_time_s: float) -> float:
    command = lerobot_record_command(CourseConfig(), root, "local/bench", task_for("red"), episodes,
                                     episode_time_s=episode_time_s, reset_time_s=0.5)
    start = time.perf_counter()
    run_lerobot_cli(command, HF_LEROBOT_CALIBRATION=str(root.parent / "calibration"))
    return time.perf_counter() - start


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m course_lib.bench record", description=__doc__)
    parser.add_argument("--episodes", type=int, default=3, help="episodes recorded by each recorder")
    parser.add_argument("--episode-time-s", type=float, default=8.0, help="episode length for lerobot-record")
    return parser.parse_args(argv)
