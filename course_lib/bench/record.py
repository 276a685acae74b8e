"""Benchmark recording: the fast recorder against ``lerobot-record``, both at 480×640.

``python -m course_lib.bench record [--episodes N] [--episode-time-s S]`` prints:

- ``fast_record_rtf_480x640``: seconds of robot time recorded per wall second by
  :func:`course_lib.record.record_demonstrations` (front + wrist cameras, H.264 video encoding,
  the per-episode save included);
- ``fast_record_save_s_per_episode``: the part of that time spent saving each episode (LeRobot's
  save, finalize and reopen), which does not overlap with rendering or encoding;
- ``fast_record_cpu_ms_per_frame``: CPU time of all the recorder's threads (control loop, the
  renderer's, the video encoders') per recorded frame. On ``cpus`` cores the real-time factor
  cannot exceed ``cpus * 1000 / fps / cpu_ms_per_frame``; compare it with the load average
  (``load_1min``, taken before the run) to tell a slow recorder from a busy machine;
- ``plain_record_rtf_96x128`` and ``randomized_record_rtf_96x128``: the fast recorder at the workshop
  camera dataset's settings (notebook 04: red cube, front + wrist at 96×128, cube poses stored), the
  same episodes and scene seeds, once as recorded and once under domain randomization
  (:class:`course_lib.sim.randomize.Randomization`, its default ranges). Only the look differs, so the
  ratio of the two is what randomization costs;
- ``lerobot_record_rtf_480x640``: the same for ``lerobot-record`` with the simulator plugins.
  It paces itself at the dataset's fps, so 1.0 is its ceiling; its start-up cost is measured by a
  run that records zero episodes and subtracted.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from course_lib.config import CourseConfig
from course_lib.datasets import load_local_dataset
from course_lib.lerobot_cli import run_lerobot_cli
from course_lib.record import RecordConfig, course_record_config, lerobot_record_command, record_demonstrations
from course_lib.sim import task_for
from course_lib.sim.randomize import Randomization


def main(argv: list[str]) -> int:
    args = _parse(argv)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        print(f"cpus={os.cpu_count()}")
        print(f"load_1min={os.getloadavg()[0]:.2f}")
        cpu_start = _cpu_s()
        fast = record_demonstrations(RecordConfig(root=scratch / "fast", num_episodes=args.episodes,
                                                  perturbation_rate=0.0), progress=False)
        print(f"fast_record_rtf_480x640={fast.realtime_factor:.2f}", flush=True)
        print(f"fast_record_save_s_per_episode={fast.save_s / fast.kept:.2f}")
        print(f"fast_record_cpu_ms_per_frame={(_cpu_s() - cpu_start) * 1000 / fast.frames:.1f}")
        for name, randomize in (("plain", None), ("randomized", Randomization())):
            report = record_demonstrations(_workshop_camera_config(scratch / name, args.episodes, randomize),
                                           progress=False)
            print(f"{name}_record_rtf_96x128={report.realtime_factor:.2f}", flush=True)
        startup_s = _time_lerobot_record(scratch / "empty", 0, args.episode_time_s)
        wall_s = _time_lerobot_record(scratch / "paced", args.episodes, args.episode_time_s)
        paced = load_local_dataset(scratch / "paced")
        recorded_s = len(paced) / paced.fps
        print(f"lerobot_record_rtf_480x640={recorded_s / (wall_s - startup_s):.2f}", flush=True)
        print(f"lerobot_record_startup_s={startup_s:.1f}")
        print(f"episodes={args.episodes}")
    return 0


def _cpu_s() -> float:
    """CPU seconds of this process, all threads (the encoders and the renderer run in their own)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _workshop_camera_config(root: Path, episodes: int, randomize: Randomization | None) -> RecordConfig:
    """Notebook 04's camera dataset at workshop scale (``course_record_config``), in ``root``, nothing spoiled."""
    config = course_record_config(CourseConfig(scale="workshop"), colors=("red",), randomize=randomize)
    return replace(config, root=root, num_episodes=episodes, perturbation_rate=0.0)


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
