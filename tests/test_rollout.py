"""The batched rollout loop: same scenes as the simulator's seeds, success and wrong-cube from the ground truth."""

import numpy as np
import pytest

from course_lib.rollout import Scene, run_episodes, seeded_scenes, summarize
from course_lib.sim import SO100Sim, ScriptedExpert


class TwinExpert:
    """The scripted expert, planned in a twin simulator reset like each scene (open loop, deterministic)."""

    def __init__(self, scenes: list[Scene], picks: list[str] | None = None):
        self.scenes, self.picks = scenes, picks or [s.cube_color for s in scenes]
        self.calls = 0

    def reset(self, n_envs: int) -> None:
        batch, self.scenes = self.scenes[:n_envs], self.scenes[n_envs:]
        picks, self.picks = self.picks[:n_envs], self.picks[n_envs:]
        self.experts = []
        for scene, pick in zip(batch, picks):
            twin = SO100Sim()
            twin.reset(scene.seed, cube_color=scene.cube_color, cubes=scene.cubes)
            self.experts.append(ScriptedExpert(twin, pick))

    def act(self, observations, tasks, active):
        self.calls += 1
        assert observations["front"].shape[1:] == (24, 32, 3) and observations["state"].shape[1:] == (6,)
        return np.stack([expert.act() for expert in self.experts])


class Hold:
    def reset(self, n_envs: int) -> None:
        pass

    def act(self, observations, tasks, active):
        return observations["state"].copy()


def test_the_expert_planned_on_each_scene_succeeds_in_order():
    scenes = [Scene(3, "green", ("green", "blue", "purple")), Scene(4, "red"), Scene(5, "yellow")]
    outcomes = run_episodes(TwinExpert(scenes), scenes, image_size=(24, 32), n_envs=2, progress=False)
    assert [o.scene for o in outcomes] == scenes
    assert all(o.success and not o.wrong_cube for o in outcomes)
    assert all(0 < o.steps < 300 for o in outcomes)
    assert all(o.failure_mode is None and o.failure_step is None for o in outcomes)
    assert [o.time_to_success_s for o in outcomes] == pytest.approx([o.steps / 30 for o in outcomes])


def test_picking_the_other_cube_is_a_wrong_cube_failure():
    scenes = [Scene(7, "green", ("green", "red"))]
    outcomes = run_episodes(TwinExpert(scenes, picks=["red"]), scenes, image_size=(24, 32), episode_length=260,
                            progress=False)
    assert not outcomes[0].success and outcomes[0].wrong_cube
    assert outcomes[0].failure_mode == "wrong_cube" and 0 < outcomes[0].failure_step < outcomes[0].steps
    assert outcomes[0].time_to_success_s is None


def test_a_policy_that_holds_still_times_out_and_the_summary_counts_it():
    scenes = seeded_scenes("blue", 2, start_seed=11)
    outcomes = run_episodes(Hold(), scenes, image_size=(24, 32), episode_length=5, progress=False)
    assert [o.steps for o in outcomes] == [5, 5] and [o.scene.seed for o in outcomes] == [11, 12]
    assert [(o.failure_mode, o.failure_step) for o in outcomes] == [("never_reached", 5)] * 2
    result = summarize(outcomes)
    assert result.success_rate == 0.0 and result.interval[0] == 0.0 and result.interval[1] > 0.5


class HoldWatchingBothCameras(Hold):
    cameras = ("front", "wrist")

    def act(self, observations, tasks, active):
        self.images = {camera: observations[camera].copy() for camera in self.cameras}
        return super().act(observations, tasks, active)


def test_a_policy_that_reads_the_wrist_camera_gets_the_wrist_image_not_the_front_one():
    policy = HoldWatchingBothCameras()
    run_episodes(policy, seeded_scenes("red", 1), image_size=(24, 32), episode_length=2, progress=False)
    assert policy.images["wrist"].shape == policy.images["front"].shape == (1, 24, 32, 3)
    assert not np.array_equal(policy.images["wrist"], policy.images["front"])


class CloseAbove(TwinExpert):
    """The expert's plan up to its hover 6 cm above the cube, then the jaws close right there."""

    HOVER_STEPS = 39  # the plan's first segment: 1.3 s at 30 Hz

    def act(self, observations, tasks, active):
        actions = super().act(observations, tasks, active)
        if self.calls <= self.HOVER_STEPS:
            self.hover = actions
            return actions
        closed = self.hover.copy()
        closed[:, 5] = 0.0  # the gripper, LeRobot 0 = closed
        return closed


def test_closing_the_jaws_above_the_cube_is_closed_too_early():
    scenes = [Scene(4, "red")]
    outcomes = run_episodes(CloseAbove(scenes), scenes, image_size=(24, 32), episode_length=70, progress=False)
    assert outcomes[0].failure_mode == "closed_too_early"
    assert CloseAbove.HOVER_STEPS < outcomes[0].failure_step < 70
    assert outcomes[0].first_close.step == outcomes[0].failure_step and outcomes[0].first_close.height > 0.04


def test_a_sampling_policy_draws_the_same_noise_on_every_run_of_the_same_scenes():
    import torch

    class Sampling(Hold):
        def __init__(self):
            self.draws = []

        def act(self, observations, tasks, active):
            self.draws.append(torch.rand(1).item())  # as SmolVLA draws its flow-matching noise
            return super().act(observations, tasks, active)

    scenes = seeded_scenes("red", 2, start_seed=5)
    first, second = Sampling(), Sampling()
    torch.manual_seed(123)
    run_episodes(first, scenes, image_size=(24, 32), episode_length=3, progress=False)
    after_first = torch.rand(1).item()
    torch.manual_seed(999)
    run_episodes(second, scenes, image_size=(24, 32), episode_length=3, progress=False)
    assert first.draws == second.draws and len(set(first.draws)) == 3
    torch.manual_seed(123)
    assert torch.rand(1).item() == after_first  # the caller's generator is left where it was


def test_non_finite_actions_and_empty_scene_lists_are_refused():
    class Broken(Hold):
        def act(self, observations, tasks, active):
            return np.full((len(tasks), 6), np.nan)

    with pytest.raises(ValueError, match="finite"):
        run_episodes(Broken(), [Scene(0, "red")], image_size=(24, 32), episode_length=3, progress=False)
    with pytest.raises(ValueError, match="no scenes"):
        run_episodes(Hold(), [], progress=False)
    with pytest.raises(ValueError, match="at least 1"):
        seeded_scenes("red", 0)


def test_the_scene_task_is_the_instruction_or_the_colour_s_standard_one():
    assert Scene(0, "purple").task == "pick the purple cube and place it in the bin"
    assert Scene(0, "purple", instruction="grab the purple block").task == "grab the purple block"


def test_an_episode_video_is_rendered_at_the_video_size_and_ends_with_the_episode():
    from course_lib.rollout import episode_video

    scene = Scene(4, "red")
    frames, success = episode_video(TwinExpert([scene]), scene, image_size=(24, 32), video_size=(48, 64))
    assert success and frames.shape[1:] == (48, 64, 3) and 2 < len(frames) < 301


class HoldWithItsOwnSquareInputSize(Hold):
    image_size = 64  # what a VLA calls the square its processor resizes to: not the size to render


def test_a_policy_s_own_image_size_attribute_is_not_taken_for_the_render_size():
    outcomes = run_episodes(HoldWithItsOwnSquareInputSize(), seeded_scenes("red", 1), episode_length=2, progress=False)
    assert outcomes[0].steps == 2


class Records(Hold):
    """Holds still and keeps every batch of observations it was given."""

    def __init__(self):
        self.observations = []

    def act(self, observations, tasks, active):
        self.observations.append(observations)
        return super().act(observations, tasks, active)


class ReadsTheCubePose(Records):
    """A privileged policy: it asks for the task cube's true pose, as ACT trained on the cube pose does."""

    privileged_state = True


def test_a_privileged_policy_is_given_the_pose_of_the_cube_its_task_names():
    scenes = [Scene(3, "green", ("green", "blue")), Scene(4, "red", ("red", "yellow"))]
    privileged, camera_only = ReadsTheCubePose(), Records()
    for policy in (privileged, camera_only):
        run_episodes(policy, scenes, image_size=(24, 32), episode_length=2, progress=False)
    for row, scene in enumerate(scenes):
        sim = SO100Sim()
        sim.reset(scene.seed, cube_color=scene.cube_color, cubes=scene.cubes)
        pose = privileged.observations[0]["environment_state"][row]
        np.testing.assert_allclose(pose, sim.cube_pose(scene.cube_color), atol=1e-6)
    assert "environment_state" not in camera_only.observations[0]
