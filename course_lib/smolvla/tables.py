"""The SmolVLA study's tables (every model on the held-out task, grounding, how the episodes failed) and its README.

Each cell is one condition measured on the VLA study's 100 seeded scenes: successes, the 95 % Wilson interval,
and how often the arm picked a cube other than the one named. The OpenVLA-recipe and ACT rows come from
``course_lib.vla.study``'s results, measured on the same scenes.
"""

from __future__ import annotations

from course_lib.evaluate.stats import rate_text
from course_lib.smolvla.backbone import BACKBONE_PLACEHOLDER

TABLE_ROWS = (  # (label, results file, condition prefix)
    ("SmolVLA base + LoRA", "smolvla", "smolvla_lora"),
    ("SmolVLA base + full fine-tune", "smolvla", "smolvla_full"),
    ("SmolVLA from scratch", "smolvla", "smolvla_scratch"),
    ("OpenVLA recipe, token head: base + LoRA", "vla", "lora"),
    ("OpenVLA recipe, token head: from scratch", "vla", "scratch"),
    ("OpenVLA recipe, OFT head: base + LoRA", "vla", "oft_lora"),
    ("OpenVLA recipe, OFT head: from scratch", "vla", "oft_scratch"),
    ("ACT (camera + joints)", "vla", "act"),
)
"""Rows with no measurement in any column are left out: a table of the first base's results has no OFT rows."""


def comparison_table(saved: dict[str, dict], demos: tuple[int, ...]) -> str:
    """Markdown: every model on the held-out task, N demonstrations per column, with 95 % intervals."""
    lines = ["| model | " + " | ".join(f"N = {n}" for n in demos) + " |", "|---" * (len(demos) + 1) + "|"]
    for label, source, prefix in TABLE_ROWS:
        measured = [saved[source].get(f"{prefix}_n{n}") for n in demos]
        if any(measured):
            lines.append(f"| {label} | " + " | ".join(map(format_cell, measured)) + " |")
    return "\n".join(lines)


def grounding_table(saved: dict[str, dict], demos: tuple[int, ...]) -> str:
    """Markdown: success per instruction on the two-cube scene, for SmolVLA, the OpenVLA recipe and ACT."""
    largest = max(demos)
    rows = (("SmolVLA base + LoRA", "smolvla", f"grounding_smolvla_lora_n{largest}"),
            ("OpenVLA recipe: base + LoRA", "vla", f"grounding_lora_n{largest}"),
            ("ACT (language-blind)", "vla", f"grounding_act_n{largest}"))
    lines = [f"| model (N = {largest}) | instruction names green | instruction names the other cube |", "|---|---|---|"]
    for label, source, prefix in rows:
        cells = [format_cell(saved[source].get(f"{prefix}_{named}")) for named in ("held_out", "other")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def failure_table(results: dict[str, dict]) -> str:
    """Markdown: how the failed episodes of each evaluated condition failed, one column per failure mode."""
    from course_lib.evaluate.failures import FAILURE_MODES

    modes = [mode for mode in FAILURE_MODES if mode != "safety_stop"]  # rollouts have no safety layer
    lines = ["| condition | successes | " + " | ".join(modes) + " |", "|---" * (len(modes) + 2) + "|"]
    for name, result in results.items():
        if "failures" in result:
            counts = [str(result["failures"].get(mode, 0)) for mode in modes]
            lines.append(f"| {name} | {result['successes']}/{result['n']} | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def format_cell(result: dict | None) -> str:
    return "not run" if result is None else rate_text(result)


def base_readme(course, saved: dict[str, dict], sizes, vla_sizes, run) -> str:
    """How the shipped base was made (``run``: its pretraining config), how to rebuild it, what the study measured."""
    return f"""# The course's pretrained SmolVLA base

LeRobot's SmolVLA (`lerobot.policies.smolvla`, unmodified) on the course's tiny SmolVLM backbone
(`data/smolvlm_tiny`){backbone_sentence(run)}, pretrained by `course_lib.smolvla.study` on the VLA study's
{vla_sizes.pretrain_episodes} simulated demonstrations of every task except the held-out green cube:
{sizes.pretrain_steps} steps at batch {run.batch_size}, lr {run.lr:g}, seed {course.seed}, front camera + joints.
{vision_comparison(saved["smolvla"])}
This folder is a LeRobot checkpoint (`pretrained_model`) whose backbone path is a placeholder
(`{BACKBONE_PLACEHOLDER}`); `course_lib.smolvla.study.install_base` copies it into the workspace with
the real path, after which `lerobot-train --policy.path=...` and `lerobot-eval --policy.path=...` load it.

Rebuild it (60–90 minutes on a 2-core CPU, after the backbone's own VLM stage: `data/smolvlm_tiny/README.md`).
The run is seeded; another machine or torch build may give slightly different weights:

    COURSE_SCALE={course.scale} COURSE_SEED={course.seed} python -m course_lib.smolvla.study --only record pretrain
    COURSE_SCALE={course.scale} python -m course_lib.smolvla.study --ship

Measured on the same 100 seeded scenes as the OpenVLA-recipe study (`python -m course_lib.smolvla.study
--only evaluate`, 95 % Wilson intervals; every episode in `episodes/`); the OpenVLA-recipe and ACT rows are
step 12's latest, from `data/vla_study`:

{comparison_table(saved, vla_sizes.demos)}

The SmolVLA base alone, before fine-tuning: {format_cell(saved["smolvla"].get("smolvla_base_held_out"))} on the
held-out task, {format_cell(saved["smolvla"].get("smolvla_base_pretraining_tasks"))} on its own pretraining tasks.

Language grounding (a green and another cube on the table, the instruction names one):

{grounding_table(saved, vla_sizes.demos)}

How the episodes failed, read off the simulator's ground truth (`course_lib.evaluate.failures`):

{failure_table(saved["smolvla"])}
"""


def backbone_sentence(run) -> str:
    """How the base's SmolVLM started: the VLM stage's weights (and whether they stayed frozen), or random."""
    options = run.policy_options
    if not options.get("load_vlm_weights"):
        return " with random weights, all of them trained"
    vision = "kept frozen" if options.get("freeze_vision_encoder") else "trained on with the actions"
    return (" after its VLM stage (`course_lib.smolvla.vlm`: it learnt to point at every cube on labelled renders), "
            f"loaded with `load_vlm_weights=true`, its vision encoder {vision}")


def vision_comparison(results: dict[str, dict]) -> str:
    """One sentence on frozen against trained vision at the same pretraining step, when both were measured."""
    frozen, trained = (results.get(f"smolvla_base{kind}_step1500_pretraining_tasks") for kind in ("_frozen_vision", ""))
    return "" if not (frozen and trained) else (
        f"Its vision encoder frozen against trained, both pretrainings at step 1500, on the same 100 seeded scenes of "
        f"their own tasks: frozen {format_cell(frozen)}, trained {format_cell(trained)}.\n")
