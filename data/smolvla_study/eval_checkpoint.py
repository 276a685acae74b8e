"""issue 25: evaluate one SmolVLA checkpoint on 100 seeded scenes, keep every episode, add a row to the study's results.

    python data/smolvla_study/eval_checkpoint.py <checkpoint> <condition name> pretraining|held_out|grounding_held_out|grounding_other
"""
import sys
import time
from pathlib import Path

from course_lib.config import load_config
from course_lib.rollout import LeRobotBatchPolicy, run_episodes, save_outcomes
from course_lib.scenes import grounding_scenes, held_out_scenes, pretraining_scenes
from course_lib.smolvla.study import episodes_dir, results_path, save_result
from course_lib.vla.study import outcome_summary

checkpoint, name, which = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
scenes = {"pretraining": lambda: pretraining_scenes(100), "held_out": lambda: held_out_scenes(100),
          "grounding_held_out": lambda: grounding_scenes(100, "held_out"),
          "grounding_other": lambda: grounding_scenes(100, "other")}[which]()
course = load_config()
start = time.perf_counter()
outcomes = run_episodes(LeRobotBatchPolicy(checkpoint), scenes, progress=False)
save_outcomes(outcomes, episodes_dir(course) / f"{name}.json")
print(name, save_result(results_path(course), name, outcome_summary(outcomes, time.perf_counter() - start)), flush=True)
