"""Domain randomization: each episode's look is drawn from its scene seed within stated ranges, changes
only pixels, is off by default, and a randomized dataset says so and is never mixed with another kind."""

import json
from dataclasses import fields

import mujoco
import numpy as np
import pytest

from course_lib.config import CourseConfig
from course_lib.datasets import load_local_dataset
from course_lib.evaluate.suites import VISUAL_FAR_VARIANTS, VISUAL_VARIANTS, suite_scenes
from course_lib.record import (
    RANDOMIZATION_FILE,
    RecordConfig,
    course_record_config,
    ensure_recorded,
    record_demonstrations,
    recorded_randomization,
)
from course_lib.sim import SO100Sim
from course_lib.sim.look import Look
from course_lib.sim.randomize import Randomization, draw_look, inside, look_for_episode
from course_lib.sim.scene import MODEL_PATH
from dataset_fixtures import make_synthetic_dataset

SIZE = (48, 64)


def small_config(root, **overrides) -> RecordConfig:
    settings = dict(num_episodes=1, image_height=SIZE[0], image_width=SIZE[1], cameras=("front",),
                    perturbation_rate=0.0)
    return RecordConfig(root=root, **(settings | overrides))


# ── the ranges and the looks drawn from them ──────────────────────────────────────────────────────
@pytest.mark.parametrize(("ranges", "message"), [
    (dict(light=(1.5, 0.5)), r"Randomization.light is a \(low, high\) brightness factor range"),
    (dict(light=0.5), r"Randomization.light is a \(low, high\)"),
    (dict(cube_shade=(0.0, 1.0)), r"Randomization.cube_shade is a \(low, high\)"),
    (dict(camera_shift_m=-0.01), r"Randomization.camera_shift_m is a half-width in \[0, 0.1\]"),
    (dict(camera_tilt_deg=45.0), r"Randomization.camera_tilt_deg is a half-width in \[0, 20\]"),
    (dict(table_rgb="0.1"), r"Randomization.table_rgb is a half-width"),
])
def test_bad_ranges_are_refused_naming_the_field_and_a_fix(ranges, message):
    with pytest.raises(ValueError, match=message) as error:
        Randomization(**ranges)
    assert "\n" not in str(error.value) and "use e.g." in str(error.value)


def test_bad_looks_are_refused():
    with pytest.raises(ValueError, match="light_elevation_deg must be within ±60"):
        Look(light_elevation_deg=70.0)
    with pytest.raises(ValueError, match="cube_shade must be a brightness factor"):
        Look(cube_shade=0.0)
    with pytest.raises(ValueError, match="table_rgb_shift must be three values in -1..1"):
        Look(table_rgb_shift=(2.0, 0.0, 0.0))


def test_the_same_seed_gives_the_same_look_and_every_range_varies_between_seeds():
    ranges = Randomization()
    assert look_for_episode(7, ranges) == look_for_episode(7, ranges)
    looks = [look_for_episode(seed, ranges) for seed in range(20)]
    varied = {field.name for field in fields(Look) if len({getattr(look, field.name) for look in looks}) == 20}
    assert varied == {field.name for field in fields(Look)} - {"cube_rgb"}  # a repaint is the suite's, not drawn


def test_no_randomization_and_off_both_give_the_recorded_look():
    assert look_for_episode(7, None) == look_for_episode(7, Randomization.off()) == Look()


def test_a_fixed_range_draws_nothing_so_narrower_settings_keep_the_stream():
    rng, untouched = np.random.default_rng(3), np.random.default_rng(3)
    assert draw_look(rng, Randomization.off()) == Look()
    assert rng.random() == untouched.random()  # the renders' later draws (arm pose, bin) stay where they were


def test_the_ranges_read_back_from_json():
    ranges = Randomization(light=(0.7, 1.3), camera_tilt_deg=2.0)
    assert Randomization.from_json(json.loads(json.dumps(ranges.to_json()))) == ranges


# ── what a look does to the scene ─────────────────────────────────────────────────────────────────
def untouched_render(qpos: np.ndarray, camera: str) -> np.ndarray:
    """The scene file rendered as written: no Look ever applied to this model."""
    model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, *SIZE) as renderer:
        renderer.update_scene(data, camera=camera)
        return renderer.render()


def test_the_default_look_renders_the_scene_file_pixel_for_pixel_even_after_a_randomized_one():
    sim = SO100Sim()
    sim.reset(3, look=look_for_episode(3, Randomization()))
    randomized = sim.render("front", *SIZE)
    sim.reset(3, look=Look())
    for camera in ("front", "wrist"):
        assert np.array_equal(sim.render(camera, *SIZE), untouched_render(sim.data.qpos, camera))
    assert not np.array_equal(randomized, sim.render("front", *SIZE))
    sim.close()


def test_a_look_changes_the_pixels_the_same_way_for_the_same_seed_and_never_the_layout():
    sim, ranges = SO100Sim(), Randomization()
    sim.reset(5)
    plain_pose, plain = sim.cube_pose("red"), sim.render("front", *SIZE)
    frames = []
    for _ in range(2):
        sim.reset(5, look=look_for_episode(5, ranges))
        assert np.array_equal(sim.cube_pose("red"), plain_pose)
        frames.append(sim.render("front", *SIZE))
    sim.reset(6, look=look_for_episode(6, ranges))
    assert np.array_equal(frames[0], frames[1]) and not np.array_equal(frames[0], plain)
    sim.close()


# ── interpolation against extrapolation ───────────────────────────────────────────────────────────
def test_every_drawn_look_lies_inside_its_ranges():
    ranges = Randomization()
    assert all(inside(ranges, look_for_episode(seed, ranges)) for seed in range(100))


def test_the_visual_suite_is_interpolation_for_the_default_ranges_and_beyond_them_extrapolation():
    appearance = {name: Look(**change["look"]) for name, change in VISUAL_VARIANTS.items() if "look" in change}
    assert set(VISUAL_VARIANTS) - set(appearance) == {"distractor"}  # a third cube: no range covers it
    assert all(inside(Randomization(), look) for look in appearance.values())
    far = {name: Look(**change["look"]) for name, change in VISUAL_FAR_VARIANTS.items()}
    assert not any(inside(Randomization(), look) for look in far.values())
    far_scenes = suite_scenes("visual_far", 2 * len(far))  # the suite that measures extrapolation
    assert [(scene.variant, scene.look) for scene in far_scenes] == 2 * list(far.items())
    narrow = Randomization(light=(0.8, 1.25), camera_shift_m=0.01, camera_tilt_deg=1.5, cube_shade=(0.85, 1.15))
    assert not any(inside(narrow, look) for look in appearance.values())  # the module docstring's narrow ranges


def test_inside_nothing_but_the_recorded_look_without_randomization_and_a_repaint_must_be_a_shade():
    assert inside(None, Look()) and not inside(None, Look(light=0.6))
    assert not inside(Randomization(), Look(cube_rgb=(0.1, 0.25, 0.85)))  # the red cube painted blue


# ── the recorder ──────────────────────────────────────────────────────────────────────────────────
@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """One episode recorded plain and twice randomized, from the same recorder seed."""
    folder = tmp_path_factory.mktemp("randomized")
    for name, ranges in (("plain", None), ("randomized", Randomization()), ("again", Randomization())):
        record_demonstrations(small_config(folder / name, randomize=ranges), progress=False)
    return folder


def test_recording_is_plain_by_default_and_a_plain_dataset_gets_no_note(recordings):
    assert RecordConfig(root=recordings / "new", num_episodes=1).randomize is None
    assert not (recordings / "plain" / RANDOMIZATION_FILE).exists()
    assert recorded_randomization(recordings / "plain") is None


def test_a_randomized_dataset_keeps_its_ranges_and_only_its_pixels_differ(recordings):
    assert recorded_randomization(recordings / "randomized") == Randomization()
    plain, randomized, again = (load_local_dataset(recordings / name) for name in ("plain", "randomized", "again"))
    assert len(plain) == len(randomized)
    for frame in (0, len(plain) // 2):
        assert np.array_equal(plain[frame]["observation.state"], randomized[frame]["observation.state"])
        assert np.array_equal(plain[frame]["action"], randomized[frame]["action"])
        image = randomized[frame]["observation.images.front"]
        assert (image - plain[frame]["observation.images.front"]).abs().max() > 0.1
        assert (image - again[frame]["observation.images.front"]).abs().max() < 0.02  # same seed, same look


def test_randomized_and_plain_episodes_are_never_mixed_in_one_dataset(recordings):
    with pytest.raises(ValueError, match="recorded with randomize=None.*record into a new root"):
        record_demonstrations(small_config(recordings / "plain", randomize=Randomization(), resume=True),
                              progress=False)
    with pytest.raises(ValueError, match="recorded with randomize=Randomization"):
        record_demonstrations(small_config(recordings / "randomized", resume=True), progress=False)
    with pytest.raises(ValueError, match="recorded with randomize=None"):  # complete, yet not this kind of data
        ensure_recorded(small_config(recordings / "plain", randomize=Randomization()), progress=False)
    assert load_local_dataset(recordings / "plain").num_episodes == 1


def test_randomization_is_refused_where_it_cannot_apply(tmp_path):
    real_arm = make_synthetic_dataset(tmp_path / "real", episodes_per_task=1, n_frames=8)
    with pytest.raises(ValueError, match="holds so100_follower episodes, not the simulator's"):
        record_demonstrations(small_config(real_arm, randomize=Randomization(), resume=True), progress=False)
    with pytest.raises(ValueError, match="has no camera"):
        small_config(tmp_path / "d", cameras=(), randomize=Randomization())
    with pytest.raises(ValueError, match="must be a course_lib.sim.randomize.Randomization"):
        small_config(tmp_path / "d", randomize={"light": (0.5, 1.7)})


def test_the_course_keeps_its_randomized_dataset_beside_the_plain_one():
    course = CourseConfig(scale="workshop")
    plain = course_record_config(course, ("red",))
    randomized = course_record_config(course, ("red",), Randomization())
    assert plain.randomize is None and randomized.randomize == Randomization()
    assert randomized.root == plain.root.with_name(plain.root.name + "_randomized")
    assert randomized.num_episodes == plain.num_episodes == 200


def test_the_preview_shows_each_scene_under_its_own_look():
    from course_lib.sim.randomize import preview_looks

    frames, captions = preview_looks([0, 1], size=(48, 64))
    assert [frame.shape for frame in frames] == [(48, 64, 3)] * 2 and not np.array_equal(frames[0], frames[1])
    light = look_for_episode(1, Randomization()).light
    assert f"light x{light:.2f}" in captions[1]
