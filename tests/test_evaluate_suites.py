"""Named suites from the shell: name=value lines with failure counts, and one-line errors for bad input."""

import numpy as np
import pytest

from course_lib import evaluate as evaluation
from course_lib.evaluate.failures import FAILURE_MODES
from course_lib.evaluate.suites import SUITES, suite_scenes


def printed_values(capsys) -> dict[str, str]:
    return dict(line.split("=", 1) for line in capsys.readouterr().out.splitlines())


def test_the_expert_on_a_spatial_position_succeeds_and_the_lines_end_with_the_rate(tmp_path, capsys):
    positions = tmp_path / "positions.txt"
    positions.write_text("# x y, metres\n0.2 0.05\n")
    assert evaluation.main(["--policy", "expert", "--suite", "spatial", "--positions", str(positions),
                            "--episodes", "1"]) == 0
    values = printed_values(capsys)
    assert list(values)[-3:] == ["success_rate", "ci_low", "ci_high"] and values["success_rate"] == "1.0"
    assert all(values[f"failures_{mode}"] == "0" for mode in FAILURE_MODES)


def test_a_random_policy_fails_and_its_failure_is_counted_once(capsys):
    assert evaluation.main(["--policy", "random", "--episodes", "1", "--episode-length", "10"]) == 0
    values = printed_values(capsys)
    assert values["suite"] == "standard" and values["success_rate"] == "0.0"
    assert sum(int(values[f"failures_{mode}"]) for mode in FAILURE_MODES) == 1


def test_the_suites_lay_out_their_scenes():
    grounding = suite_scenes("grounding", 2, start_seed=20)
    assert [s.seed for s in grounding] == [20, 21] and all(len(s.cubes) == 2 for s in grounding)
    assert grounding[0].cube_color == "green" and grounding[1].cube_color != "green"
    spatial = suite_scenes("spatial", 3, positions=[(0.2, 0.05)])
    assert [s.cube_xy for s in spatial] == [(0.2, 0.05)] * 3
    assert suite_scenes("standard", 2)[1].seed == 10_001
    assert SUITES == ("standard", "spatial", "grounding", "language", "visual", "visual_far")
    with pytest.raises(ValueError, match="valid suites: standard, spatial, grounding"):
        suite_scenes("hard", 2)
    with pytest.raises(ValueError, match="spatial suite only"):
        suite_scenes("standard", 2, positions=[(0.2, 0.05)])


@pytest.mark.parametrize(("content", "message"), [
    ("0.2 0.05\n0.2 zero\n", "line 2 ('0.2 zero'): expected two numbers"),
    ("0.2 0.05 0.1\n", "line 1 ('0.2 0.05 0.1'): expected two numbers"),
    ("\n0.30 0.0\n", "line 2 ('0.30 0.0'): cube_xy (0.3, 0.0) is outside the reachable region"),
    ("# nothing\n", "holds no positions"),
])
def test_bad_position_files_are_one_line_errors_naming_the_line(tmp_path, capsys, content, message):
    positions = tmp_path / "positions.txt"
    positions.write_text(content)
    assert evaluation.main(["--policy", "expert", "--suite", "spatial", "--positions", str(positions)]) == 2
    assert message in capsys.readouterr().err


def test_unknown_suites_zero_episodes_a_missing_policy_and_stray_options_are_refused(capsys):
    with pytest.raises(SystemExit):
        evaluation.main(["--policy", "expert", "--suite", "hard"])
    assert "choose from 'standard', 'spatial', 'grounding', 'language', 'visual'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluation.main(["--policy", "expert", "--episodes", "0"])
    assert "--episodes: must be at least 1, got 0" in capsys.readouterr().err
    assert evaluation.main([]) == 2
    assert "name a checkpoint to evaluate, or a suite" in capsys.readouterr().err
    assert evaluation.main(["--policy", "expert", "--temporal-ensemble", "0.01"]) == 2
    assert "the expert policy has none: drop them" in capsys.readouterr().err
    assert evaluation.main(["checkpoint", "--episodes-file", "episodes.json"]) == 2
    assert "records the episodes of a suite run: add --suite standard" in capsys.readouterr().err


def test_the_table_frame_figure_draws_the_region_the_simulator_accepts(tmp_path):
    from course_lib.evaluate.table_frame import main, reachable_outline
    from course_lib.sim.scene import CUBE_RADIUS_RANGE

    outline = reachable_outline()
    radii = np.hypot(*outline.T)
    assert radii.min() == pytest.approx(CUBE_RADIUS_RANGE[0]) and radii.max() == pytest.approx(CUBE_RADIUS_RANGE[1])
    assert main([str(tmp_path / "frame.png")]) == 0 and (tmp_path / "frame.png").stat().st_size > 10_000


def test_the_language_suite_tells_each_scene_in_other_words_or_in_the_learner_s(tmp_path, capsys):
    from course_lib.evaluate.language import PARAPHRASES

    told = [scene.task for scene in suite_scenes("language", len(PARAPHRASES) + 1)]
    assert told[0] == "put the red cube in the bin" and told[-1] == told[0] and len(set(told)) == len(PARAPHRASES)
    instructions = tmp_path / "mine.txt"
    instructions.write_text("# one per line\nfetch the red cube\n\n")
    assert evaluation.main(["--policy", "expert", "--suite", "language", "--instructions", str(instructions),
                            "--episodes", "1"]) == 0
    assert printed_values(capsys)["success_rate"] == "1.0"  # the expert reads no words: a control
    instructions.write_text("# nothing but a comment\n")
    assert evaluation.main(["--policy", "expert", "--suite", "language", "--instructions", str(instructions)]) == 2
    assert "holds no instructions" in capsys.readouterr().err
    instructions.write_text("fetch the red cube\n")
    assert evaluation.main(["--policy", "expert", "--instructions", str(instructions)]) == 2
    assert "add --suite language" in capsys.readouterr().err


def test_new_words_reach_the_model_as_pieces_of_its_tokenizer():
    from transformers import AutoTokenizer

    from course_lib.config import DATA_DIR
    from course_lib.evaluate.language import instruction_tokens, new_words
    from course_lib.sim import task_for

    instruction = "grab the red cube, then place it in the container"
    assert new_words(instruction, [task_for("red"), task_for("blue")]) == ["grab", "then", "container"]
    tokenizer = AutoTokenizer.from_pretrained(DATA_DIR / "smolvlm_tiny")
    pieces = instruction_tokens(instruction, tokenizer)
    assert "".join(pieces).replace("Ġ", " ").strip() == instruction


def test_an_expert_asked_for_more_scenes_than_it_was_given_says_so():
    from course_lib.evaluate.suites import ExpertPolicy
    from course_lib.rollout import seeded_scenes

    expert = ExpertPolicy(seeded_scenes("red", 1))
    with pytest.raises(ValueError, match="given 1 more scene"):
        expert.reset(2)


def test_the_scenes_keep_their_old_import_paths():
    """``course_lib.scenes`` holds them now; the notebooks and learners' code of before still import them."""
    from course_lib import rollout, scenes
    from course_lib.evaluate import DEFAULT_START_SEED, suites
    from course_lib.vla import study

    assert (rollout.Scene, rollout.seeded_scenes) == (scenes.Scene, scenes.seeded_scenes)
    assert (suites.suite_scenes, suites.read_positions, suites.EDGE_POSITIONS) == (
        scenes.suite_scenes, scenes.read_positions, scenes.EDGE_POSITIONS)
    assert (study.held_out_scenes, study.grounding_scenes) == (scenes.held_out_scenes, scenes.grounding_scenes)
    assert DEFAULT_START_SEED == scenes.DEFAULT_START_SEED
