"""Per-episode files round-trip, and a suite reads per variant with the paired test on the same seeds."""

import pytest

from course_lib.evaluate.failures import FirstClose
from course_lib.evaluate.paired import paired_comparison
from course_lib.evaluate.variants import ALL_SCENES, by_variant, plot_by_variant, variant_table
from course_lib.rollout import EpisodeOutcome, load_outcomes, save_outcomes
from course_lib.scenes import suite_scenes


def outcomes_on(scenes, solved_seeds):
    return [EpisodeOutcome(scene=scene, success=scene.seed in solved_seeds, steps=300, wrong_cube=False,
                           failure_mode=None if scene.seed in solved_seeds else "missed_grasp",
                           first_close=FirstClose(step=40, distance=0.01, height=0.002))
            for scene in scenes]


def test_saved_outcomes_read_back_equal_looks_and_extra_cubes_included(tmp_path):
    scenes = suite_scenes("visual", 12)  # every variant: looks with tuples, a third cube
    outcomes = outcomes_on(scenes, {scenes[0].seed, scenes[5].seed})
    path = tmp_path / "episodes.json"
    save_outcomes(outcomes, path)
    assert load_outcomes(path) == outcomes


def test_an_unreadable_episodes_file_names_the_command_that_writes_one(tmp_path):
    broken = tmp_path / "episodes.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="--episodes-file"):
        load_outcomes(broken)


def test_a_suite_reads_per_variant_and_the_policies_pair_on_the_same_seeds():
    scenes = suite_scenes("visual", 12)
    dim = [scene.seed for scene in scenes if scene.variant == "dim_light"]
    plain = outcomes_on(scenes, set())
    randomized = outcomes_on(scenes, set(dim))
    results = by_variant(randomized)
    assert sum(results["dim_light"].successes) == len(dim) == 2
    assert sum(results["bright_light"].successes) == 0
    assert list(results)[-1] == ALL_SCENES and len(results[ALL_SCENES].successes) == 12
    rows = {row["variant"]: row for row in variant_table({"plain": plain, "randomized": randomized})}
    assert rows["dim_light"]["plain"].startswith("0/2") and rows["dim_light"]["randomized"].startswith("2/2")
    comparison = paired_comparison(plain, randomized)
    assert (comparison.only_a, comparison.only_b) == (0, 2)
    figure = plot_by_variant({"plain": plain, "randomized": randomized})
    assert len(figure.axes[0].patches) == 2 * len(results)
