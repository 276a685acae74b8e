"""The VLA study: held-out protocol, evaluation scenes, results, shipped base, the notebook's helpers."""


import json

import numpy as np
import pytest

from course_lib import exercises
from course_lib.config import CourseConfig
from course_lib.vla.action_tokenizer import ActionTokenizer
from course_lib.vla.datasets import HELD_OUT_COLOR, PRETRAIN_COLORS, finetuning_config, pretraining_config
from course_lib.vla.plots import minmax_bins, plot_memory, plot_tokenization, round_trip_error
from course_lib.vla.readmes import base_readme, results_table, vlm_readme
from course_lib.vla.study import SHIPPED_BASE, STUDY_SIZES, conditions, grounding_scenes, held_out_scenes, pretraining_scenes


@pytest.fixture
def course(tmp_path) -> CourseConfig:
    return CourseConfig(scale="smoke", workspace=tmp_path)


def test_the_held_out_colour_is_never_a_pretraining_target_but_may_be_a_distractor(course):
    pretrain = pretraining_config(course, 8)
    assert HELD_OUT_COLOR not in pretrain.colors and set(pretrain.colors) == set(PRETRAIN_COLORS)
    assert HELD_OUT_COLOR in pretrain.distractor_colors
    finetune = finetuning_config(course, 2)
    assert finetune.colors == (HELD_OUT_COLOR,) and finetune.seed != pretrain.seed
    assert finetuning_config(course, 10).seed != finetuning_config(course, 25).seed


def test_randomized_and_posed_sets_are_the_same_scenes_in_folders_of_their_own(course):
    from course_lib.sim.randomize import Randomization

    plain, posed = finetuning_config(course, 25), finetuning_config(course, 25, privileged_state=True)
    randomized = pretraining_config(course, 8, randomize=Randomization())
    assert posed.privileged_state and not plain.privileged_state and posed.seed == plain.seed
    assert randomized.randomize == Randomization() and randomized.seed == pretraining_config(course, 8).seed
    assert len({plain.root, posed.root, randomized.root, pretraining_config(course, 8).root}) == 4


def test_every_regime_is_evaluated_on_the_same_held_out_seeds(course):
    table = conditions(course)
    demos = STUDY_SIZES["smoke"].demos[-1]
    names = {f"lora_n{demos}", f"scratch_n{demos}", f"act_n{demos}"}
    assert names <= set(table)
    assert len({tuple(table[name][2]) for name in names | {"base_held_out"}}) == 1
    assert all(scene.cube_color == HELD_OUT_COLOR for scene in table["base_held_out"][2])


def test_grounding_puts_the_same_pair_of_cubes_down_and_names_each_in_turn():
    named_green, named_other = grounding_scenes(8, "held_out"), grounding_scenes(8, "other")
    for green, other in zip(named_green, named_other):
        assert green.seed == other.seed and green.cubes == other.cubes and green.cubes[0] == HELD_OUT_COLOR
        assert green.cube_color == HELD_OUT_COLOR and other.cube_color == other.cubes[1] != HELD_OUT_COLOR
    assert {scene.cube_color for scene in pretraining_scenes(8)} == set(PRETRAIN_COLORS)
    assert [s.seed for s in held_out_scenes(3)] == [s.seed for s in pretraining_scenes(3)]


def test_results_table_and_readme_show_the_measured_numbers(course):
    results = {"lora_n25": {"successes": 7, "n": 10, "success_rate": 0.7, "ci_low": 0.397, "ci_high": 0.892,
                            "wrong_cube": 1, "wall_s": 3.0}}
    table = results_table(results)
    assert "| lora_n25 | 7/10 | 40–89 % | 1 |" in table
    readme = base_readme(course, STUDY_SIZES[course.scale], results)
    assert table in readme and "python -m course_lib.vla.study --only record vlm pretrain" in readme


def _tokenizer() -> ActionTokenizer:
    return ActionTokenizer(low=[-100.0] * 5 + [0.0], high=[100.0] * 5 + [100.0], vocab_size=600)


def test_round_trip_error_is_within_half_a_bin_and_leaves_the_clip_counter_alone():
    tok = _tokenizer()
    values = np.random.default_rng(0).uniform(tok.low, tok.high, (50, 6))
    tok.clipped_count = 3
    assert np.all(round_trip_error(tok, values) <= tok.bin_width / 2 + 1e-9) and tok.clipped_count == 3


def test_per_batch_min_max_bins_one_action_differently_in_two_batches():
    same = np.array([[10.0, 0, 0, 0, 0, 50]])
    batch_a = np.concatenate([same, [[-50.0, -1, -1, -1, -1, 0], [50.0, 1, 1, 1, 1, 100]]])
    batch_b = np.concatenate([same, [[0.0, -1, -1, -1, -1, 0], [20.0, 1, 1, 1, 1, 100]]])
    assert minmax_bins(batch_a)[0, 0] != minmax_bins(batch_b)[0, 0]
    tok = _tokenizer()
    assert tok.encode_bins(batch_a)[0, 0] == tok.encode_bins(batch_b)[0, 0]


def test_the_notebook_figures_draw():
    tok = _tokenizer()
    actions = np.linspace(tok.low, tok.high, 40)
    assert len(plot_tokenization(tok, actions).axes) == 2
    assert len(plot_memory({"fp32": 6.0, "bnb8": 3.5, "bnb4": 3.0}).axes[0].patches) == 3


def test_the_token_exercise_accepts_the_rule_and_rejects_an_off_by_one(capsys):
    tok = _tokenizer()
    x = 2 * (10.0 - tok.low[0]) / (tok.high[0] - tok.low[0]) - 1
    by_hand = tok.vocab_size - int(np.digitize(x, np.linspace(-1, 1, 256)))
    assert exercises.check_action_token(by_hand, tok, 10.0, joint=0)
    assert not exercises.check_action_token(by_hand + 1, tok, 10.0, joint=0)
    assert not exercises.check_action_token(None, tok, 10.0, joint=0)
    assert "not attempted" in capsys.readouterr().out


def test_the_lora_count_exercise_matches_the_formula_for_a_tiny_base():
    from course_lib.vla.base import BaseModelConfig, build_base_model, instruction_corpus, train_text_tokenizer

    config = BaseModelConfig.tiny()
    model = build_base_model(config, train_text_tokenizer(instruction_corpus()))
    text = model.config.text_config
    head_dim = text.hidden_size // text.num_attention_heads
    kv = text.num_key_value_heads * head_dim
    per_layer = 2 * 8 * (2 * text.hidden_size) + 2 * 8 * (text.hidden_size + kv)  # q and o; k and v
    assert exercises.check_lora_count(text.num_hidden_layers * per_layer, model, rank=8)
    assert not exercises.check_lora_count(123, model, rank=8)


def test_course_lib_evaluate_recognises_a_vla_run(tmp_path):
    from course_lib import evaluate
    from course_lib.vla import checkpoints

    assert evaluate.RUN_FILE == checkpoints.RUN_FILE
    (tmp_path / "best").mkdir()
    assert not evaluate.is_vla_run(tmp_path)
    (tmp_path / "best" / checkpoints.RUN_FILE).write_text("{}")
    assert evaluate.is_vla_run(tmp_path) and evaluate.is_vla_run(tmp_path / "best")


def test_the_tokenizer_knows_every_cube_colour_of_the_scene():
    from course_lib.sim.scene import CUBE_COLORS
    from course_lib.vla.base import COLOURS

    assert COLOURS == CUBE_COLORS


def test_the_shipped_base_is_small_safetensors_with_its_statistics_and_readme():
    files = {path.name for path in SHIPPED_BASE.iterdir()}
    assert {"config.json", "model.safetensors", "action_tokenizer.json", "state_tokenizer.json", "README.md"} <= files
    assert not [name for name in files if name.endswith((".bin", ".pt", ".pkl"))]
    assert sum(path.stat().st_size for path in SHIPPED_BASE.iterdir()) < 25 * 2**20
    assert json.loads((SHIPPED_BASE / "results.json").read_text())


def test_the_shipped_base_reads_the_camera_image():
    """The bug upstream OpenVLA hid (openvla#346): same state and words, another image, other actions."""
    from course_lib.sim import SO100Sim
    from course_lib.vla.policy import VLAPolicy

    policy = VLAPolicy.from_folder(SHIPPED_BASE)
    sim = SO100Sim()
    sim.reset(0, cube_color="red")
    image, state = sim.render("front", 96, 128)[None], sim.joint_positions()[None].astype(np.float32)
    task = ["pick the red cube and place it in the bin"]
    seen = policy.generate(image, task, state)[0]
    np.testing.assert_array_equal(policy.generate(image, task, state)[0], seen)  # deterministic
    blind = policy.generate(np.zeros_like(image), task, state)[0]
    assert np.abs(seen - blind).max() > 5.0  # degrees: without the image the plan changes


def test_bench_vla_prints_every_name_the_issue_asks_for(capsys):
    from course_lib.bench import vla

    assert vla.main(["--steps", "1", "--generations", "1", "--batch-size", "2"]) == 0
    names = {line.split("=")[0] for line in capsys.readouterr().out.splitlines() if "=" in line}
    assert {"lora_step_ms", "generate_hz_peft", "generate_hz_merged", "fp32_footprint_mb", "bnb8_footprint_mb",
            "bnb4_footprint_mb", "trainable_params", "total_params",
            "smolvla_step_ms", "smolvla_lora_step_ms", "smolvla_actions_per_s", "token_actions_per_s",
            "oft_actions_per_s"} <= names


def test_a_study_result_counts_its_failures_by_mode():
    from course_lib.rollout import EpisodeOutcome, Scene
    from course_lib.vla.study import outcome_summary

    outcomes = [EpisodeOutcome(Scene(1, "green"), True, 120, False),
                EpisodeOutcome(Scene(2, "green"), False, 300, False, failure_mode="never_reached", failure_step=300),
                EpisodeOutcome(Scene(3, "green"), False, 300, True, failure_mode="wrong_cube", failure_step=90),
                EpisodeOutcome(Scene(4, "green"), False, 300, False, failure_mode="never_reached", failure_step=300)]
    summary = outcome_summary(outcomes, wall_s=1.0)
    assert summary["successes"] == 1 and summary["wrong_cube"] == 1
    assert summary["failures"]["never_reached"] == 2 and summary["failures"]["wrong_cube"] == 1
    assert sum(summary["failures"].values()) == 3


def test_an_evaluation_keeps_every_episode_it_summarises(tmp_path):
    from course_lib.evaluate.suites import ExpertPolicy
    from course_lib.vla.study import evaluate_policy

    scenes = held_out_scenes(2)
    summary = evaluate_policy(ExpertPolicy(scenes), scenes, progress=False, episodes_file=tmp_path / "expert.json")
    episodes = json.loads((tmp_path / "expert.json").read_text())
    assert [e["scene"]["seed"] for e in episodes] == [s.seed for s in scenes]
    assert sum(e["success"] for e in episodes) == summary["successes"] == 2


def test_the_vlm_readme_tabulates_every_evaluation_the_tower_phase_too(course):
    tower_phase = {"step": 250, "where_mm_mean": float("nan"), "where_mm_p90": float("nan"), "seeing_mm_mean": 61.2,
                   "where_mm_by_colour": {}, "colours_accuracy": None, "in_bin_accuracy": None, "open_accuracy": None}
    history = [tower_phase] + [
        {"step": step, "where_mm_mean": mm, "where_mm_p90": 2 * mm, "colours_accuracy": 0.1, "average_answer_mm": 99.0,
         "in_bin_accuracy": 0.9, "open_accuracy": 0.5, "seeing_mm_mean": 30.4,
         "where_mm_by_colour": {c: mm for c in ("red", "blue", "green", "yellow", "purple")}}
        for step, mm in ((500, 117.6), (1000, 90.8))]
    readme = vlm_readme(course, STUDY_SIZES[course.scale], {"history": history, "best_step": 1000})
    assert "| 250 | 61 | – | – | – | – | – | – |" in readme  # only the tower learnt: no answers yet
    assert "| 500 | 30 | 118 | 235 | 118 | 10 % | 90 % | 50 % |" in readme and "step 1000 of" in readme
    assert "python -m course_lib.vla.study --ship-vlm" in readme and "scores 99 mm" in readme


def test_the_shipped_vlm_stage_loads_and_its_record_backs_the_readme():
    from course_lib.vla.study import SHIPPED_VLM
    from course_lib.vla.vlm import load_vlm

    model, processor = load_vlm(SHIPPED_VLM)
    assert type(model).__name__ == "FastVlmForConditionalGeneration"
    assert sum(path.stat().st_size for path in SHIPPED_VLM.iterdir()) < 25 * 2**20
    progress = json.loads((SHIPPED_VLM / "vlm_progress.json").read_text())
    best = next(entry for entry in progress["history"] if entry["step"] == progress["best_step"])
    assert best["where_mm_mean"] == progress["best_where_mm"] < best["average_answer_mm"]
    assert f"step {progress['best_step']} of" in (SHIPPED_VLM / "README.md").read_text()


def test_runs_from_two_bases_get_two_names(tmp_path):
    from course_lib.vla.study import base_tag

    for name, weights in (("a", b"one base"), ("b", b"another base"), ("a_copy", b"one base")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.safetensors").write_bytes(weights)
    assert base_tag(tmp_path / "a") != base_tag(tmp_path / "b")
    assert base_tag(tmp_path / "a") == base_tag(tmp_path / "a_copy") and len(base_tag(tmp_path / "a")) == 8
