"""SmolVLA on step 7's held-out protocol: pretrain, then LoRA / full fine-tune / from scratch, against the others.

``COURSE_SCALE=workshop python -m course_lib.smolvla.study [--only STEP ...]`` pretrains LeRobot's SmolVLA
(on the course's tiny SmolVLM backbone) on the VLA study's pretraining set, fine-tunes it on N
demonstrations of the held-out task with LoRA (LeRobot's ``--peft`` path) and with every weight, trains
the same model from scratch on the same N, and evaluates all of them on the VLA study's seeded scenes.
Every run goes through ``course_lib.train``, the loop ACT uses (validation loss, early stopping, the
best checkpoint, resume); ``lerobot_train_command`` prints the equivalent ``lerobot-train`` command.

Results land in ``<workspace>/results/smolvla_study_<scale>.json``; :func:`comparison_table` puts them
beside the OpenVLA-recipe model and ACT from ``course_lib.vla.study`` (same scenes, same seeds).
"""

from __future__ import annotations

import fcntl
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from course_lib import cli
from course_lib.config import DATA_DIR, CourseConfig, load_config
from course_lib.record import ensure_recorded
from course_lib.scenes import grounding_scenes, held_out_scenes, pretraining_scenes
from course_lib.smolvla.backbone import BACKBONE_PLACEHOLDER, SHIPPED_BACKBONE
from course_lib.smolvla.tables import base_readme, comparison_table, failure_table, grounding_table
from course_lib.vla.datasets import finetuning_config, pretraining_config
from course_lib.vla.study import STUDY_SIZES as VLA_STUDY_SIZES, load_results, outcome_summary, run_dir
from course_lib.vla.study import results_path as vla_results_path

SHIPPED_VLA_RESULTS = DATA_DIR / "vla_base" / "results.json"  # the OpenVLA-recipe study's first results
SHIPPED_BASE = DATA_DIR / "smolvla_base"
"""The SmolVLA base the course ships (pretrained at workshop scale by this module; see its README.md)."""
FREEZE_VISION = True
"""Keep the VLM stage's vision encoder as it is while SmolVLA pretrains (LeRobot's default for a pretrained VLM):
the action loss carries no signal about where cubes are, and the stage's encoder already locates them. Measured
both ways (``--other-vision``; data/smolvla_study): frozen 4/100 against trained 0/100 at step 1500, p = 0.12."""
PRETRAIN_OTHER_VISION = "smolvla_pretrain_frozen_vision" if not FREEZE_VISION else "smolvla_pretrain_trained_vision"
OTHER_VISION_CONDITION = PRETRAIN_OTHER_VISION.replace("pretrain", "base") + "_pretraining_tasks"
REGIMES = ("lora", "full", "scratch")
STEPS = ("record", "pretrain", "finetune", "evaluate")
LORA = {"r": 16, "lora_alpha": 16}
"""LeRobot's SmolVLA default targets (the action expert's q/v and its projections). LeRobot's docs use
r = α = 64 on the 450 M model; the tiny expert is 48 wide, so r = 16 already spans a third of it."""


@dataclass(frozen=True)
class SmolVLAStudySizes:
    """Steps and learning rates per run; the datasets and evaluation sizes are the VLA study's."""

    pretrain_steps: int
    finetune_steps: int
    scratch_steps: int
    pretrain_lr: float = 2e-4
    lora_lr: float = 1e-3
    """LeRobot's PEFT docs: 1e-3 for LoRA, against 1e-4 for a full fine-tune."""
    full_lr: float = 1e-4
    scratch_lr: float = 2e-4


STUDY_SIZES = {
    "smoke": SmolVLAStudySizes(pretrain_steps=4, finetune_steps=4, scratch_steps=4),
    # A 2-core CPU, one thread per run: 1.1–2.3 steps/s at batch 32 (6000 steps: 57 min, 87 min beside other runs).
    "workshop": SmolVLAStudySizes(pretrain_steps=6000, finetune_steps=1000, scratch_steps=1000),
    "full": SmolVLAStudySizes(pretrain_steps=30_000, finetune_steps=5000, scratch_steps=10_000),
}


def train_config(course: CourseConfig, dataset_root: Path, name: str, steps: int, lr: float,
                 pretrained_path: Path | None = None, peft: dict[str, Any] | None = None,
                 policy_options: dict[str, Any] | None = None):
    """The ``course_lib.train`` config of one SmolVLA run: front camera + joints, as ACT in step 7."""
    from course_lib.train import CAMERA_FEATURES, preset

    return preset(course.scale, "smolvla", dataset_root, run_dir(course, name), features=CAMERA_FEATURES,
                  steps=steps, lr=lr, threads=1, seed=course.seed, pretrained_path=pretrained_path, peft=peft,
                  policy_options=policy_options or {})


def backbone_options(freeze_vision: bool = FREEZE_VISION, backbone: Path = SHIPPED_BACKBONE) -> dict[str, Any]:
    """SmolVLA's VLM settings: the backbone's learnt weights when it holds them (:mod:`course_lib.smolvla.vlm`),
    with the vision encoder frozen or not; none when it holds only a config (random weights, all trained)."""
    if not (backbone / "model.safetensors").is_file():
        return {}
    return {"vlm_model_name": str(backbone), "load_vlm_weights": True, "freeze_vision_encoder": freeze_vision}


def pretrain_config(course: CourseConfig, freeze_vision: bool = FREEZE_VISION):
    """SmolVLA pretrained on the backbone; ``freeze_vision`` other than the course's choice is the comparison run."""
    sizes = STUDY_SIZES[course.scale]
    root = pretraining_config(course, VLA_STUDY_SIZES[course.scale].pretrain_episodes).root
    name = "smolvla_pretrain" if freeze_vision == FREEZE_VISION else PRETRAIN_OTHER_VISION
    return train_config(course, root, name, sizes.pretrain_steps, sizes.pretrain_lr,
                        policy_options=backbone_options(freeze_vision))


def base_model_dir(course: CourseConfig) -> Path:
    """The pretrained base, as ``--policy.path`` takes it: its best checkpoint's ``pretrained_model``."""
    return run_dir(course, "smolvla_pretrain") / "checkpoints" / "best" / "pretrained_model"


def replace_in_json_files(folder: Path, old: str, new: str) -> None:
    for file in folder.glob("*.json"):
        file.write_text(file.read_text().replace(old, new))


def install_base(course: CourseConfig, source: Path = SHIPPED_BASE) -> Path:
    """Copy the shipped base into the workspace, pointing it at this checkout's backbone folder.

    A LeRobot checkpoint names its backbone (and its tokenizer) by absolute path; the shipped copy
    holds a placeholder instead, filled in here, so the installed folder is an ordinary checkpoint:
    ``lerobot-train --policy.path=<it>`` and ``lerobot-eval --policy.path=<it>`` both load it. The
    json files are written again on every call, so after the checkout moves they name its new place.
    """
    target = course.checkpoints_dir / "smolvla_base_shipped" / "pretrained_model"
    if not (target / "model.safetensors").is_file():
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(source, target, ignore=shutil.ignore_patterns("README.md", "*.json"))
    for file in source.glob("*.json"):
        if file.name != "results.json":
            (target / file.name).write_text(file.read_text().replace(BACKBONE_PLACEHOLDER, str(SHIPPED_BACKBONE)))
    return target


def ensure_base(course: CourseConfig, rebuild: bool = False) -> Path:
    """The SmolVLA base to fine-tune (``--policy.path``): the shipped one, or (``rebuild=True``, or none
    shipped) one pretrained here, about 60–90 minutes at workshop scale on a 2-core CPU; a killed run resumes."""
    if not rebuild and (SHIPPED_BASE / "model.safetensors").is_file():
        return install_base(course)
    ensure_recorded(pretraining_config(course, VLA_STUDY_SIZES[course.scale].pretrain_episodes))
    train_run(pretrain_config(course))
    return base_model_dir(course)


def ship_base(course: CourseConfig) -> Path:
    """Copy the study's pretrained base into ``data/smolvla_base``, its backbone path made a placeholder."""
    source = base_model_dir(course)
    if not (source / "model.safetensors").is_file():
        raise FileNotFoundError(f"no pretrained SmolVLA at {source}: run `python -m course_lib.smolvla.study --only "
                                f"record pretrain` first (COURSE_SCALE={course.scale}).")
    shutil.rmtree(SHIPPED_BASE, ignore_errors=True)
    shutil.copytree(source, SHIPPED_BASE, ignore=shutil.ignore_patterns("train_config.json"))
    replace_in_json_files(SHIPPED_BASE, str(SHIPPED_BACKBONE), BACKBONE_PLACEHOLDER)
    results = load_results(results_path(course))
    (SHIPPED_BASE / "results.json").write_text(json.dumps(results, indent=2))
    if episodes_dir(course).is_dir():
        shutil.copytree(episodes_dir(course), SHIPPED_BASE / "episodes")
    readme = base_readme(course, saved_results(course), STUDY_SIZES[course.scale], VLA_STUDY_SIZES[course.scale],
                         pretrain_config(course))
    (SHIPPED_BASE / "README.md").write_text(readme)
    return SHIPPED_BASE


def finetune_config(course: CourseConfig, demos: int, regime: str, base: Path | None = None):
    """``lora`` (adapters on the base), ``full`` (every weight of the base) or ``scratch`` (no base).

    ``base`` defaults to the study's own pretraining run; the notebook passes the shipped base."""
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; the regimes: {', '.join(REGIMES)}")
    sizes = STUDY_SIZES[course.scale]
    root = finetuning_config(course, demos).root
    name = f"smolvla_{regime}_n{demos}"
    if regime == "scratch":
        return train_config(course, root, name, sizes.scratch_steps, sizes.scratch_lr)
    lr = sizes.lora_lr if regime == "lora" else sizes.full_lr
    if base is not None and base != base_model_dir(course):
        name += "_shipped"  # the notebook's runs on the shipped base, beside the study's own
    return train_config(course, root, name, sizes.finetune_steps, lr, pretrained_path=base or base_model_dir(course),
                        peft=dict(LORA) if regime == "lora" else None)


def lerobot_train_command(config) -> list[str]:
    """The ``lerobot-train`` command that trains what ``config`` does (without the course's early stopping)."""
    command = ["lerobot-train", f"--dataset.repo_id=local/{Path(config.dataset_root).name}",
               f"--dataset.root={config.dataset_root}", f"--steps={config.steps}", f"--batch_size={config.batch_size}",
               f"--policy.optimizer_lr={config.lr}", "--policy.device=cpu", "--policy.push_to_hub=false",
               "--num_workers=0", f"--output_dir={config.output_dir}_lerobot"]
    if config.pretrained_path is not None:
        command.append(f"--policy.path={config.pretrained_path}")
    else:
        command.append("--policy.type=smolvla")
        command += [f"--policy.{name}={_cli_value(value)}" for name, value in config.policy_options.items()]
    command += [f"--peft.{name}={value}" for name, value in (config.peft or {}).items()]
    return command


def _cli_value(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(map(str, value)) + "]"
    return str(value).lower() if isinstance(value, bool) else str(value)


def train_run(config):
    from course_lib.train import train

    result = train(config)
    print(f"{config.output_dir.name}: {result.stop_reason} at step {result.final_step}, best step {result.best_step} "
          f"(val {result.best_val_loss:.4f}), {result.wall_s:.0f} s", flush=True)
    return result


def conditions(course: CourseConfig) -> dict[str, tuple[Path, list]]:
    """Every (run folder, scenes) evaluated, by result name: the VLA study's scenes, same seeds."""
    n = VLA_STUDY_SIZES[course.scale].eval_episodes
    demos = VLA_STUDY_SIZES[course.scale].demos
    table = {"smolvla_base_held_out": (run_dir(course, "smolvla_pretrain"), held_out_scenes(n)),
             "smolvla_base_pretraining_tasks": (run_dir(course, "smolvla_pretrain"), pretraining_scenes(n))}
    if run_dir(course, PRETRAIN_OTHER_VISION).is_dir():  # the vision comparison, once pretrained (--other-vision)
        table[OTHER_VISION_CONDITION] = (run_dir(course, PRETRAIN_OTHER_VISION), pretraining_scenes(n))
    for n_demos in demos:
        for regime in REGIMES:
            table[f"smolvla_{regime}_n{n_demos}"] = (run_dir(course, f"smolvla_{regime}_n{n_demos}"), held_out_scenes(n))
    largest = max(demos)
    for named in ("held_out", "other"):
        table[f"grounding_smolvla_lora_n{largest}_{named}"] = (run_dir(course, f"smolvla_lora_n{largest}"),
                                                               grounding_scenes(n, named))
    return table


def results_path(course: CourseConfig) -> Path:
    return course.workspace / "results" / f"smolvla_study_{course.scale}.json"


def episodes_dir(course: CourseConfig) -> Path:
    """Every evaluated episode's outcome, one file per condition: what paired tests are computed from."""
    return course.workspace / "results" / f"smolvla_study_{course.scale}_episodes"


def evaluate_all(course: CourseConfig, names: list[str] | None = None, progress: bool = True) -> dict:
    """Evaluate the named conditions (default: all) that are not in the saved results yet."""
    from course_lib.rollout import LeRobotBatchPolicy, run_episodes, save_outcomes

    path, table = results_path(course), conditions(course)
    unknown = sorted(set(names or ()) - set(table))
    if unknown:
        raise ValueError(f"unknown conditions {unknown}; valid ones at this scale: {', '.join(table)}")
    for name, (folder, scenes) in table.items():
        if (names and name not in names) or name in load_results(path):
            continue
        start = time.perf_counter()
        outcomes = run_episodes(LeRobotBatchPolicy(folder), scenes, progress=progress)
        save_outcomes(outcomes, episodes_dir(course) / f"{name}.json")
        summary = save_result(path, name, outcome_summary(outcomes, time.perf_counter() - start))
        print(name, summary, flush=True)
    return load_results(path)


def save_result(path: Path, name: str, summary: dict) -> dict:
    """Add one condition to the results file under a lock, so two evaluations running side by side
    (two terminals, or two cores of a workshop laptop) both keep their rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        results = {**load_results(path), name: summary}
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(results, indent=2))
        temporary.replace(path)
    return summary


STEP12_RESULTS = {  # file in data/vla_study → {its condition name: the name the tables read}
    "results_towerfirst_workshop.json": {"oft_n25": "oft_lora_n25"},
    "results_oft_workshop.json": {"oft_scratch_n25": "oft_scratch_n25"},
    "results_workshop.json": {"act_n10": "act_n10", "act_n25": "act_n25"},
}
"""Step 12's latest rows on the same held-out scenes, episodes in ``data/vla_study``: the OFT head on the tower-first
base, and ACT on today's expert."""


def saved_results(course: CourseConfig) -> dict[str, dict]:
    """This study's results and the VLA study's, as :func:`comparison_table` and :func:`grounding_table` take them."""
    vla = {}
    if course.scale == "workshop":  # the shipped results were measured at workshop scale
        vla.update(load_results(SHIPPED_VLA_RESULTS))
        for file, names in STEP12_RESULTS.items():
            measured = load_results(DATA_DIR / "vla_study" / file)
            vla.update({ours: measured[theirs] for theirs, ours in names.items() if theirs in measured})
    vla.update(load_results(vla_results_path(course)))  # this workspace's own runs win
    return {"smolvla": load_results(results_path(course)), "vla": vla}


def run_study(course: CourseConfig, steps: tuple[str, ...] = STEPS, progress: bool = True) -> dict:
    vla_sizes = VLA_STUDY_SIZES[course.scale]
    if "record" in steps:
        ensure_recorded(pretraining_config(course, vla_sizes.pretrain_episodes), progress)
        for demos in vla_sizes.demos:
            ensure_recorded(finetuning_config(course, demos), progress)
    if "pretrain" in steps:
        train_run(pretrain_config(course))
    if "finetune" in steps:
        for demos in vla_sizes.demos:
            for regime in REGIMES:
                train_run(finetune_config(course, demos, regime))
    return evaluate_all(course, progress=progress) if "evaluate" in steps else {}


def parse_run(name: str) -> tuple[str, int]:
    """``"lora_n25"`` → ``("lora", 25)``, or a message listing what a run name looks like."""
    regime, _, demos = name.rpartition("_n")
    if regime not in REGIMES or not demos.isdigit():
        raise ValueError(f"{name!r} is not a run name: write <regime>_n<demos> with a regime among "
                         f"{', '.join(REGIMES)}, e.g. lora_n25")
    return regime, int(demos)


def _main(argv: list[str]) -> int:
    parser = cli.parser("Pretrain SmolVLA, fine-tune it on a held-out task (LoRA, full, scratch), compare.",
                        prog="python -m course_lib.smolvla.study")
    parser.add_argument("--only", nargs="+", choices=STEPS, default=list(STEPS), help="run only these steps")
    parser.add_argument("--runs", nargs="+", metavar="REGIME_nN",
                        help="fine-tune only these runs, e.g. lora_n25 full_n25 (with --only finetune)")
    parser.add_argument("--conditions", nargs="+", help="evaluate only these result names")
    parser.add_argument("--ship", action="store_true", help=f"copy the pretrained base to {SHIPPED_BASE}")
    parser.add_argument("--other-vision", action="store_true",
                        help=f"pretrain {PRETRAIN_OTHER_VISION} instead (the vision encoder "
                             f"{'trained' if FREEZE_VISION else 'frozen'}), to compare (with --only pretrain)")
    args = parser.parse_args(argv)
    course = load_config()
    if args.ship:
        print(f"shipped={ship_base(course)}")
        return 0
    if args.other_vision:
        train_run(pretrain_config(course, freeze_vision=not FREEZE_VISION))
        return 0
    if args.runs:
        for regime, demos in map(parse_run, args.runs):
            train_run(finetune_config(course, demos, regime))
        return 0
    results = evaluate_all(course, args.conditions) if args.conditions else run_study(course, tuple(args.only))
    for name, values in results.items():
        for key in ("success_rate", "ci_low", "ci_high", "wrong_cube"):
            print(f"{name}_{key}={values[key]}")
    if results:
        demos = VLA_STUDY_SIZES[course.scale].demos
        saved = saved_results(course)
        print(comparison_table(saved, demos), grounding_table(saved, demos), failure_table(saved["smolvla"]),
              sep="\n\n")
    print(f"sizes={json.dumps(asdict(STUDY_SIZES[course.scale]))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
