"""A change of look changes only the pixels, for one episode, and the visual suite names each change."""

import json

import numpy as np
import pytest

from course_lib import evaluate as evaluation
from course_lib.evaluate.suites import VISUAL_VARIANTS, suite_scenes
from course_lib.sim import SO100PickPlaceEnv
from course_lib.sim.look import Look


@pytest.fixture
def env():
    env = SO100PickPlaceEnv(image_size=(48, 64))
    yield env
    env.close()


def front(env, **options) -> tuple[np.ndarray, np.ndarray]:
    observation, _ = env.reset(seed=3, options=options)
    return observation["pixels"]["front"].astype(int), observation["agent_pos"]


@pytest.mark.parametrize("look", [Look(light=0.6), Look(camera_shift=(0.0, 0.02, 0.0)), Look(camera_pitch_deg=3.0),
                                  Look(cube_rgb=(0.55, 0.05, 0.05))])
def test_a_look_changes_the_image_not_the_state_and_lasts_one_episode(env, look):
    as_recorded, state = front(env)
    changed, changed_state = front(env, look=look)
    assert np.abs(changed - as_recorded).max() > 20 and np.array_equal(state, changed_state)
    assert np.array_equal(front(env)[0], as_recorded), "the next reset without a look must look as recorded"


def test_a_dimmer_light_darkens_the_image(env):
    assert front(env, look=Look(light=0.6))[0].mean() < front(env)[0].mean() - 10


def test_bad_looks_are_refused():
    with pytest.raises(ValueError, match="brightness factor"):
        Look(light=0.0)
    with pytest.raises(ValueError, match="three values in 0..1"):
        Look(cube_rgb=(1.0, 2.0, 0.0))
    with pytest.raises(ValueError, match="must be a course_lib.sim.look.Look"):
        SO100PickPlaceEnv().reset(seed=0, options={"look": {"light": 0.5}})


def test_the_visual_suite_runs_each_change_in_turn_and_reports_each(capsys, tmp_path):
    scenes = suite_scenes("visual", len(VISUAL_VARIANTS))
    assert [scene.variant for scene in scenes] == list(VISUAL_VARIANTS)
    assert scenes[-1].cubes == ("red", "blue", "yellow") and scenes[0].look == Look(light=0.6)
    episodes_file = tmp_path / "episodes.json"
    assert evaluation.main(["--policy", "expert", "--suite", "visual", "--episodes", "2",
                            "--episodes-file", str(episodes_file)]) == 0
    values = dict(line.split("=", 1) for line in capsys.readouterr().out.splitlines())
    assert values["variant_dim_light"] == "1/1" and values["variant_bright_light"] == "1/1"
    episodes = json.loads(episodes_file.read_text())
    assert [(e["scene"]["variant"], e["success"]) for e in episodes] == [("dim_light", True), ("bright_light", True)]
