"""The SmolVLA study's tables: every model on the held-out task, grounding, and how the episodes failed.

Each cell is one condition measured on the VLA study's 100 seeded scenes: successes, the 95 % Wilson interval,
and how often the arm picked a cube other than the one named. The OpenVLA-recipe and ACT rows come from
``course_lib.vla.study``'s results, measured on the same scenes.
"""

from __future__ import annotations

TABLE_ROWS = (  # (label, results file, condition prefix)
    ("SmolVLA base + LoRA", "smolvla", "smolvla_lora"),
    ("SmolVLA base + full fine-tune", "smolvla", "smolvla_full"),
    ("SmolVLA from scratch", "smolvla", "smolvla_scratch"),
    ("OpenVLA recipe, OFT head: base + LoRA", "vla", "oft_lora"),
    ("OpenVLA recipe, OFT head: from scratch", "vla", "oft_scratch"),
    ("ACT (camera + joints)", "vla", "act"),
)


def comparison_table(saved: dict[str, dict], demos: tuple[int, ...]) -> str:
    """Markdown: every model on the held-out task, N demonstrations per column, with 95 % intervals."""
    lines = ["| model | " + " | ".join(f"N = {n}" for n in demos) + " |", "|---" * (len(demos) + 1) + "|"]
    for label, source, prefix in TABLE_ROWS:
        cells = [format_cell(saved[source].get(f"{prefix}_n{n}")) for n in demos]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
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
    from course_lib.evaluate.stats import rate_text

    return "not run" if result is None else rate_text(result)
