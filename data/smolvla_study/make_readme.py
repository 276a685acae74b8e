"""Write data/smolvla_study/README.md from the measured files beside it (issue 25's runs); run from the checkout."""
import json
from pathlib import Path

from course_lib.evaluate import mcnemar_exact, rate_text

HERE = Path(__file__).parent
results = json.loads((HERE / "results_workshop.json").read_text())
towers = json.loads((HERE / "tower_choice.json").read_text())
stage = json.loads(Path("data/smolvlm_tiny/vlm_stage.json").read_text())


def successes(path: Path) -> list[bool]:
    return [episode["success"] for episode in json.loads(path.read_text())]


def paired(a: Path, b: Path) -> str:
    first, second = successes(a), successes(b)
    only_a = sum(x and not y for x, y in zip(first, second))
    only_b = sum(y and not x for x, y in zip(first, second))
    return f"{only_a} vs {only_b} discordant, p = {mcnemar_exact(only_a, only_b):.2g}"


def row(name: str) -> str:
    return rate_text(results[name]) if name in results else "not run"


episodes, step12 = HERE / "episodes", Path("data/vla_study/episodes")
step12_results = {name: json.loads(Path(f"data/vla_study/results_{file}workshop.json").read_text())
                  for name, file in (("towerfirst", "towerfirst_"), ("oft", "oft_"), ("act", ""))}
probe_rows = "\n".join(
    f"| {name} | {t['backbone']['patch_size']} | {t['backbone']['vision_hidden']} | {t['backbone']['vision_layers']} "
    f"| {t['seeing_mm_by_step']['1000']:.0f} | {t['step_ms_median']:.0f} |"
    for name, t in towers.items() if "step_ms_median" in t)
w128, w64 = towers["stage_w128_stopped_at_6000"], {h["step"]: h for h in stage["history"]}
text = f"""# SmolVLA on a VLM-pretrained backbone (issue 25), measured

Every figure here was measured at workshop scale on a 2-core CPU, one thread per run, on the VLA study's seeded
scenes (100 each; held-out green scenes are seeds 10000-10099, the same as step 12's and ACT's rows). Every
episode is in `episodes/` (`course_lib.rollout` outcomes); `results_workshop.json` holds the summaries.

## 1. Which vision tower: patch size and width (the VLM stage, tower phase)

`tower_choice.sh`: the SmolVLM stage (`python -m course_lib.smolvla.vlm`) trained on the seeing loss alone for 1000
steps at batch 32, on cached renders; the error is the seeing head's mean distance to the truth (all five cube
colours and the gripper) on 300 fresh scenes, read off the connector's image tokens (what SmolVLA's expert reads).

| run | patch (px) | vision width | vision layers | error at step 1000 (mm) | median step (ms) |
|---|---|---|---|---|---|
{probe_rows}

Then two full stages (8000 steps, the first 6000 seeing only): width 64 reached {w64[6000]['seeing_mm_mean']:.0f} mm at step
6000 ({w64[6000]['minutes']} min) and {w64[8000]['seeing_mm_mean']:.0f} mm at 8000 ({w64[8000]['minutes']} min, now shipped in
`data/smolvlm_tiny`); width 128 reached {w128['seeing_mm_by_step']['6000']:.0f} mm at step 6000 ({w128['minutes_by_step']['6000']} min,
beside other runs) and was stopped there. Width 128 locates better per step; per minute the two are close, and the
course kept width 64, the shape the earlier SmolVLA base had, for its cheaper SmolVLA steps. Smaller patches (8 px,
4x the tokens) learnt slower and cost 3.3x per step. The stage's written answers ("where is the green cube?" in
centimetres) stayed near the average-place baseline: {w64[8000]['where_mm_mean']:.0f} mm against {w64[8000].get('average_answer_mm', float('nan')):.0f} mm.

## 2. SmolVLA pretrained on it

`python -m course_lib.smolvla.study --only pretrain`: LeRobot's SmolVLA with `load_vlm_weights=true` on that
backbone, the vision encoder trained on (`freeze_vision_encoder=false`), 600 demonstrations of red, blue, yellow
and purple, 6000 steps at batch 32 (69 min; best validation loss 0.066 at step 6000).

| condition | successes |
|---|---|
| base, its own four tasks | {row('smolvla_base_pretraining_tasks')} |
| base, held-out green | {row('smolvla_base_held_out')} |

Frozen against trained vision (`--other-vision` ran the same pretraining with `freeze_vision_encoder=true`; both
stopped at step 1500, where their validation losses were 0.146 and 0.147), on the same 100 scenes of their own
tasks (the frozen run was then stopped, to give its core to the other): frozen
{row('smolvla_base_frozen_vision_step1500_pretraining_tasks')}, trained
{row('smolvla_base_step1500_pretraining_tasks')} ({paired(episodes / 'smolvla_base_frozen_vision_step1500_pretraining_tasks.json', episodes / 'smolvla_base_step1500_pretraining_tasks.json')}).
(Both were first evaluated with their weights rounded to bfloat16 on the way in, before the course loaded SmolVLA
checkpoints exactly, and again after: the same 4 and 0.)

## 3. Fine-tuned on 25 green demonstrations (held-out scenes)

| model | N = 25 |
|---|---|
| SmolVLA base + LoRA (`--peft`, r = 16) | {row('smolvla_lora_n25')} |
| SmolVLA base + full fine-tune | {row('smolvla_full_n25')} |
| SmolVLA from scratch | {row('smolvla_scratch_n25')} |
| OpenVLA recipe, OFT head, base + LoRA (step 12) | {rate_text(step12_results['towerfirst']['oft_n25'])} |
| OpenVLA recipe, OFT head, from scratch (step 12) | {rate_text(step12_results['oft']['oft_scratch_n25'])} |
| ACT, camera + joints (step 12) | {rate_text(step12_results['act']['act_n25'])} |

Paired on the same scenes: LoRA against scratch {paired(episodes / 'smolvla_lora_n25.json', episodes / 'smolvla_scratch_n25.json')};
against the OFT-head LoRA {paired(episodes / 'smolvla_lora_n25.json', step12 / 'towerfirst_oft_lora_n25.json')};
against ACT {paired(episodes / 'smolvla_lora_n25.json', step12 / 'act_n25.json')}; the full fine-tune against scratch
{paired(episodes / 'smolvla_full_n25.json', episodes / 'smolvla_scratch_n25.json')}.

Grounding (a green and another cube on the table, the instruction names one), LoRA N = 25: names green
{row('grounding_smolvla_lora_n25_held_out')}; names the other cube {row('grounding_smolvla_lora_n25_other')}.

How they failed (`course_lib.evaluate.failures`): in 82-85 of 100 episodes of the base and its LoRA the grasp point
never came over the cube, as before the VLM stage (78-91). The backbone's image tokens now locate cubes to about
3 cm, yet the action expert does not turn that into a reach at this size and length of training.
"""
(HERE / "README.md").write_text(text)
print(text)
