"""The VLA guide's claim, measured: pretrained base + LoRA vs the same model from scratch vs ACT.

``COURSE_SCALE=workshop python -m course_lib.vla.study [--only STEP ...]`` records the datasets, trains the
VLM stage on labelled renders (:mod:`course_lib.vla.vlm`), pretrains the base from it, fine-tunes it on N demonstrations of the held-out task (LoRA), trains the same architecture
from scratch and ACT on the same N, and evaluates everything on the same seeded scenes. Each step
resumes where a killed run stopped; results land in ``<workspace>/results/vla_study_<scale>.json`` and
are printed as ``name=value`` lines, e.g. ``lora_n25_success_rate=…``.

The evaluation scenes: held-out task = the green cube with one other cube beside it (seeds from
``DEFAULT_START_SEED``); forgetting = the pretraining colours in turn; grounding = a green and a
second cube on the table, each named in turn, on the same seeds (:mod:`course_lib.scenes` defines them, so
the evaluation suites share them; they are re-exported here).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from course_lib import cli
from course_lib.config import DATA_DIR, CourseConfig, load_config
from course_lib.evaluate.failures import count_failures
from course_lib.record import ensure_recorded
from course_lib.rollout import EpisodeOutcome, run_episodes, save_outcomes, summarize
from course_lib.scenes import Scene, grounding_scenes, held_out_scenes, pretraining_scenes
from course_lib.vla.base import BaseModelConfig
from course_lib.vla.datasets import finetuning_config, pretraining_config
from course_lib.vla.readmes import base_readme, vlm_readme


@dataclass(frozen=True)
class StudySizes:
    """How big each part of the study is at a scale; the code path is the same at every scale."""

    pretrain_episodes: int
    demos: tuple[int, ...]
    vlm_steps: int
    vlm_tower_steps: int
    """Of the VLM stage's steps, how many come first with the tower learning to point alone (the seeing loss):
    at workshop scale 2000 of 3000 gave 58 mm "where" answers on unseen scenes, against 81 mm at best for the
    earlier stage's 4000 steps trained all together (data/vla_vlm/README.md; data/vla_study/tower_first/ shows why)."""
    pretrain_steps: int
    lora_steps: int
    scratch_steps: int
    act_steps: int
    eval_episodes: int
    """Episodes per condition in the study (100: an interval narrow enough to compare)."""
    notebook_episodes: int
    """Episodes per evaluation in notebook 04b (a batch of 20 costs about as much as a few single ones)."""
    model: BaseModelConfig = field(default_factory=BaseModelConfig)
    pretrain_head: str = "oft"
    """How the base writes actions in pretraining: OpenVLA-OFT's parallel L1 head. Fine-tuning may keep it
    (``oft``) or learn OpenVLA's action tokens on top (``lora``)."""
    pretrain_lr: float = 5e-4
    lora_lr: float = 1e-3
    scratch_lr: float = 5e-4
    eval_every: int = 200


STUDY_SIZES = {
    "smoke": StudySizes(pretrain_episodes=8, demos=(2,), vlm_steps=4, vlm_tower_steps=2, pretrain_steps=4, lora_steps=4, scratch_steps=4,
                        act_steps=4, eval_episodes=2, notebook_episodes=2, model=BaseModelConfig.tiny(), eval_every=2),
    # Measured on a 2-core CPU, one thread per run: pretraining with its questions ≈ 1.5–1.9 steps/s; the
    # shipped base stopped early at step 3000 (best at 2000) after 33 min. LoRA and scratch runs ≈ 2–3.5 steps/s.
    "workshop": StudySizes(pretrain_episodes=600, demos=(10, 25, 50), vlm_steps=3000, vlm_tower_steps=2000,
                           pretrain_steps=3000, lora_steps=1000,
                           scratch_steps=1500, act_steps=1500, eval_episodes=100,
                           notebook_episodes=20),
    "full": StudySizes(pretrain_episodes=1000, demos=(10, 25, 50), vlm_steps=30_000, vlm_tower_steps=20_000,
                       pretrain_steps=30_000, lora_steps=3000,
                       scratch_steps=5000, act_steps=5000, eval_episodes=100,
                       notebook_episodes=100),
}
STEPS = ("record", "vlm", "pretrain", "finetune", "act", "evaluate")
SHIPPED_BASE = DATA_DIR / "vla_base"
"""The base the course ships (pretrained at workshop scale by this module; see its README.md)."""
SHIPPED_VLM = DATA_DIR / "vla_vlm"
"""The VLM stage the course ships (trained at workshop scale by this module): where robot pretraining starts."""


def run_dir(course: CourseConfig, name: str) -> Path:
    return course.checkpoints_dir / f"{name}_{course.scale}"


def vla_config(course: CourseConfig, regime: str, datasets: list[Path], output: str, steps: int, lr: float,
               base_dir: Path | None = None, init_dir: Path | None = None, head: str = "tokens"):
    from course_lib.vla.train import VLATrainConfig

    sizes = STUDY_SIZES[course.scale]
    return VLATrainConfig(output_dir=run_dir(course, output), regime=regime, dataset_roots=datasets,
                          base_dir=base_dir, init_dir=init_dir, model=sizes.model, steps=steps, lr=lr, threads=1,
                          eval_every=sizes.eval_every, seed=course.seed, head=head)


def vlm_config(course: CourseConfig):
    from course_lib.vla.vlm import VLMStageConfig

    sizes = STUDY_SIZES[course.scale]
    small = course.scale == "smoke"
    return VLMStageConfig(output_dir=run_dir(course, "vlm"), model=sizes.model, steps=sizes.vlm_steps,
                          tower_steps=sizes.vlm_tower_steps, threads=1,
                          seed=course.seed, eval_every=2 if small else 500, eval_scenes=8 if small else 300)


def train_vlm_stage(course: CourseConfig, progress: bool = True):
    """The VLM stage: questions about random renders, no actions (resumes a killed run)."""
    from course_lib.vla.vlm import train_vlm

    return train_vlm(vlm_config(course), progress)


def vlm_checkpoint(course: CourseConfig) -> Path:
    """Where pretraining starts: this workspace's VLM stage when it ran here, else the shipped one."""
    trained_here = run_dir(course, "vlm") / "best"
    if (trained_here / "config.json").is_file() or not (SHIPPED_VLM / "config.json").is_file():
        return trained_here
    return SHIPPED_VLM


def pretrain(course: CourseConfig, progress: bool = True):
    """The base: the VLM stage's weights trained on every pretraining task (resumes a killed run)."""
    from course_lib.vla.train import train_vla

    sizes = STUDY_SIZES[course.scale]
    root = pretraining_config(course, sizes.pretrain_episodes).root
    init = vlm_checkpoint(course)
    if not (init / "config.json").is_file():
        raise FileNotFoundError(f"no VLM stage at {init}: run `python -m course_lib.vla.study --only vlm` first "
                                f"(COURSE_SCALE={course.scale}).")
    return train_vla(vla_config(course, "pretrain", [root], "vla_pretrain", sizes.pretrain_steps,
                                sizes.pretrain_lr, init_dir=init, head=sizes.pretrain_head), progress)


def ensure_base(course: CourseConfig, rebuild: bool = False, progress: bool = True) -> Path:
    """The base to fine-tune: the shipped one, or (``rebuild=True``, or none shipped) one pretrained here.

    Rebuilding records the pretraining set and trains at the course's scale: about 40 minutes at
    workshop scale on a 2-core CPU. A killed rebuild resumes where it stopped.
    """
    if not rebuild and (SHIPPED_BASE / "config.json").is_file():
        return SHIPPED_BASE
    ensure_recorded(pretraining_config(course, STUDY_SIZES[course.scale].pretrain_episodes), progress)
    if not (SHIPPED_VLM / "config.json").is_file():
        train_vlm_stage(course, progress)
    return pretrain(course, progress).best_dir


def ship_base(course: CourseConfig) -> Path:
    """Copy the pretrained base into ``data/vla_base`` with a README of how it was made and what it scores."""
    import shutil

    best = run_dir(course, "vla_pretrain") / "best"
    if not (best / "config.json").is_file():
        raise FileNotFoundError(f"no pretrained base at {best}: run `python -m course_lib.vla.study --only record "
                                f"pretrain` first (COURSE_SCALE={course.scale}).")
    shutil.rmtree(SHIPPED_BASE, ignore_errors=True)
    shutil.copytree(best, SHIPPED_BASE, ignore=shutil.ignore_patterns("training_state.pt"))
    saved = load_results(results_path(course))
    results = {name: saved[name] for name in conditions(course) if name in saved}  # the study's order
    (SHIPPED_BASE / "results.json").write_text(json.dumps(results, indent=2))
    if episodes_dir(course).is_dir():
        shutil.copytree(episodes_dir(course), SHIPPED_BASE / "episodes")
    vlm_progress = run_dir(course, "vlm") / "vlm_progress.json"
    if vlm_progress.is_file():
        shutil.copy(vlm_progress, SHIPPED_BASE / "vlm_progress.json")
    (SHIPPED_BASE / "README.md").write_text(base_readme(course, STUDY_SIZES[course.scale], results))
    return SHIPPED_BASE


def ship_vlm(course: CourseConfig) -> Path:
    """Copy the VLM stage's best checkpoint into ``data/vla_vlm`` with its measured curve and a README."""
    import shutil

    run = run_dir(course, "vlm")
    if not (run / "best" / "config.json").is_file():
        raise FileNotFoundError(f"no VLM stage at {run}: run `python -m course_lib.vla.study --only vlm` first "
                                f"(COURSE_SCALE={course.scale}).")
    from course_lib.vla.renders import fresh_scenes
    from course_lib.vla.vlm import average_answer_mm

    progress = json.loads((run / "vlm_progress.json").read_text())
    measured_on = fresh_scenes(vlm_config(course).eval_scenes)  # the run's own unseen scenes (same seeds)
    for entry in progress["history"]:  # a run from before the baseline was recorded lacks it
        entry.setdefault("average_answer_mm", average_answer_mm(measured_on))
    shutil.rmtree(SHIPPED_VLM, ignore_errors=True)
    shutil.copytree(run / "best", SHIPPED_VLM)
    (SHIPPED_VLM / "vlm_progress.json").write_text(json.dumps(progress, indent=2))
    (SHIPPED_VLM / "README.md").write_text(vlm_readme(course, STUDY_SIZES[course.scale], progress))
    return SHIPPED_VLM


FINETUNE_REGIMES = ("lora", "oft", "full", "scratch")
"""``lora`` is LoRA learning OpenVLA's action tokens on the base; ``oft`` is LoRA keeping the base's OpenVLA-OFT head
(:mod:`course_lib.vla.oft`); ``full`` trains every weight and ``scratch`` a fresh model, both with that head."""


def finetune(course: CourseConfig, demos: int, regime: str, progress: bool = True, base_dir: Path | None = None):
    """``lora``, ``oft`` or ``full`` on the base, or ``scratch`` (the same architecture, fresh), on ``demos``
    held-out demonstrations.

    ``base_dir`` defaults to the study's own pretraining run; the notebook passes the shipped base
    (its runs are then named ``vla_<regime>_base-<tag>_n<demos>``, the tag from the base's weights, so two bases'
    runs never share a folder)."""
    from course_lib.vla.train import train_vla

    if regime not in FINETUNE_REGIMES:
        raise ValueError(f"unknown fine-tuning regime {regime!r}; choose one of {', '.join(FINETUNE_REGIMES)}")
    sizes = STUDY_SIZES[course.scale]
    root = finetuning_config(course, demos).root
    name = f"vla_{regime}_n{demos}" if base_dir is None else f"vla_{regime}_base-{base_tag(base_dir)}_n{demos}"
    if regime == "scratch":
        return train_vla(vla_config(course, "scratch", [root], f"vla_scratch_n{demos}", sizes.scratch_steps,
                                    sizes.scratch_lr, head=sizes.pretrain_head), progress)
    config = vla_config(course, "full" if regime == "full" else "lora", [root], name, sizes.lora_steps,
                        sizes.scratch_lr if regime == "full" else sizes.lora_lr,
                        base_dir=base_dir or run_dir(course, "vla_pretrain") / "best",
                        head="tokens" if regime == "lora" else sizes.pretrain_head)
    return train_vla(config, progress)


def base_tag(base_dir: Path) -> str:
    """Eight hex digits of the sha256 of a base's weights: which base a fine-tuning run started from."""
    import hashlib

    digest = hashlib.sha256()
    with open(Path(base_dir) / "model.safetensors", "rb") as weights:
        for block in iter(lambda: weights.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:8]


def train_act(course: CourseConfig, demos: int):
    """ACT from the front camera and joints on the same demonstrations: the course's non-VLA baseline."""
    from course_lib.train import CAMERA_FEATURES, preset, train

    config = preset(course.scale, "act", finetuning_config(course, demos).root, run_dir(course, f"act_green_n{demos}"),
                    features=CAMERA_FEATURES, steps=STUDY_SIZES[course.scale].act_steps, threads=1)
    return train(config)


def outcome_summary(outcomes: list[EpisodeOutcome], wall_s: float) -> dict:
    result = summarize(outcomes, wall_s)
    return {"successes": sum(result.successes), "n": len(outcomes), "success_rate": result.success_rate,
            "ci_low": result.interval[0], "ci_high": result.interval[1],
            "wrong_cube": sum(o.wrong_cube for o in outcomes), "wall_s": round(wall_s, 1),
            "failures": count_failures([o.failure_mode for o in outcomes])}


def evaluate_policy(policy, scenes: list[Scene], progress: bool = True, episodes_file: Path | None = None) -> dict:
    """Roll ``policy`` out on ``scenes``; the summary, and (with ``episodes_file``) every episode's outcome as JSON."""
    start = time.perf_counter()
    outcomes = run_episodes(policy, scenes, progress=progress)
    if episodes_file is not None:
        save_outcomes(outcomes, episodes_file)
    return outcome_summary(outcomes, time.perf_counter() - start)


def conditions(course: CourseConfig) -> dict[str, tuple]:
    """Every (policy folder, kind, scenes) the study evaluates, by result name."""
    sizes = STUDY_SIZES[course.scale]
    n = sizes.eval_episodes
    base = run_dir(course, "vla_pretrain")
    table: dict[str, tuple] = {"base_held_out": (base, "vla", held_out_scenes(n)),
                               "base_pretraining_tasks": (base, "vla", pretraining_scenes(n))}
    for demos in sizes.demos:
        for regime in FINETUNE_REGIMES:
            table[f"{regime}_n{demos}"] = (run_dir(course, f"vla_{regime}_n{demos}"), "vla", held_out_scenes(n))
        table[f"act_n{demos}"] = (run_dir(course, f"act_green_n{demos}"), "act", held_out_scenes(n))
    largest = max(sizes.demos)
    table[f"lora_n{largest}_pretraining_tasks"] = (run_dir(course, f"vla_lora_n{largest}"), "vla", pretraining_scenes(n))
    for named in ("held_out", "other"):
        table[f"grounding_lora_n{largest}_{named}"] = (run_dir(course, f"vla_lora_n{largest}"), "vla",
                                                       grounding_scenes(n, named))
        table[f"grounding_act_n{largest}_{named}"] = (run_dir(course, f"act_green_n{largest}"), "act",
                                                      grounding_scenes(n, named))
    return table


def load_batch_policy(folder: Path, kind: str):
    if kind == "act":
        from course_lib.rollout import LeRobotBatchPolicy

        return LeRobotBatchPolicy(folder)
    from course_lib.vla.policy import VLAPolicy

    return VLAPolicy.from_folder(folder)


def results_path(course: CourseConfig) -> Path:
    return course.workspace / "results" / f"vla_study_{course.scale}.json"


def evaluate_all(course: CourseConfig, names: list[str] | None = None, progress: bool = True) -> dict:
    """Evaluate the named conditions (default: all), adding to the saved results so a rerun skips the done ones."""
    path = results_path(course)
    table = conditions(course)
    unknown = sorted(set(names or ()) - set(table))
    if unknown:
        raise ValueError(f"unknown conditions {unknown}; valid ones at this scale: {', '.join(table)}")
    for name, (folder, kind, scenes) in table.items():
        if (names and name not in names) or name in load_results(path):
            continue
        outcome = evaluate_policy(load_batch_policy(folder, kind), scenes, progress,
                                  episodes_file=episodes_dir(course) / f"{name}.json")
        results = {**load_results(path), name: outcome}  # re-read: another evaluation may have added some
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2))
        print(name, outcome, flush=True)
    return load_results(path)


def episodes_dir(course: CourseConfig) -> Path:
    """Where each evaluated condition's per-episode outcomes are kept (seed, colour, success, failure mode...)."""
    return course.workspace / "results" / f"vla_study_{course.scale}_episodes"


def load_results(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def run_study(course: CourseConfig, steps: tuple[str, ...] = STEPS, progress: bool = True) -> dict:
    sizes = STUDY_SIZES[course.scale]
    if "record" in steps:
        ensure_recorded(pretraining_config(course, sizes.pretrain_episodes), progress)
        for demos in sizes.demos:
            ensure_recorded(finetuning_config(course, demos), progress)
    if "vlm" in steps:
        print(train_vlm_stage(course, progress))
    if "pretrain" in steps:
        print(pretrain(course, progress))
    if "finetune" in steps:
        for demos in sizes.demos:
            for regime in FINETUNE_REGIMES:
                print(finetune(course, demos, regime, progress))
    if "act" in steps:
        for demos in sizes.demos:
            print(train_act(course, demos))
    return evaluate_all(course, progress=progress) if "evaluate" in steps else {}


def _main(argv: list[str]) -> int:
    parser = cli.parser("Pretrain a small VLA, fine-tune it on a held-out task, compare with scratch and ACT.",
                        prog="python -m course_lib.vla.study")
    parser.add_argument("--only", nargs="+", choices=STEPS, default=list(STEPS), help="run only these steps")
    parser.add_argument("--conditions", nargs="+", help="evaluate only these result names")
    parser.add_argument("--ship", action="store_true", help=f"copy the pretrained base to {SHIPPED_BASE}")
    parser.add_argument("--ship-vlm", action="store_true", help=f"copy the VLM stage to {SHIPPED_VLM}")
    args = parser.parse_args(argv)
    course = load_config()
    if args.ship:
        print(f"shipped={ship_base(course)}")
        return 0
    if args.ship_vlm:
        print(f"shipped={ship_vlm(course)}")
        return 0
    if args.conditions:
        results = evaluate_all(course, args.conditions)
    else:
        results = run_study(course, tuple(args.only))
    for name, values in results.items():
        for key in ("success_rate", "ci_low", "ci_high", "wrong_cube"):
            print(f"{name}_{key}={values[key]}")
    print(f"sizes={json.dumps(asdict(STUDY_SIZES[course.scale]), default=str)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
