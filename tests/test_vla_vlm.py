"""The VLM stage (labelled renders, scene questions, its training run), the OFT head, and the new base layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from course_lib.vla import renders as vla_renders
from course_lib.vla.base import (COURSE_FILE, BaseModelConfig, build_base_model, build_processor, instruction_corpus,
                                 load_base, load_model_config, train_text_tokenizer)
from course_lib.vla.policy import VLAPolicy
from course_lib.vla.prompt import IGNORE_INDEX
from course_lib.vla.questions import NO, YES, scene_question, scene_question_batch
from course_lib.vla.renders import Renders, load_shard, render_scenes
from course_lib.vla.train import VLATrainConfig, keep_frozen_norms_still, train_vla
from course_lib.vla.vlm import VLMStageConfig, load_vlm, train_vlm

TINY = BaseModelConfig.tiny()


@pytest.fixture(scope="module")
def scenes() -> Renders:
    return render_scenes(vla_renders.FRESH_SEED, 24)


@pytest.fixture(scope="module")
def processor():
    return build_processor(TINY, train_text_tokenizer(instruction_corpus()))


@pytest.fixture
def small_shards(monkeypatch):
    monkeypatch.setattr(vla_renders, "SHARD_SIZE", 16)


# ── Renders ─────────────────────────────────────────────────────────────────────────────────


def test_a_seed_always_renders_the_same_scene_and_its_labels(scenes):
    again = render_scenes(vla_renders.FRESH_SEED + 3, 2)
    np.testing.assert_array_equal(again.images, scenes.images[3:5])
    np.testing.assert_array_equal(again.cube_xy, scenes.cube_xy[3:5])
    assert not np.array_equal(scenes.images[0], scenes.images[1])


def test_renders_draw_their_looks_from_the_recorders_randomizer_and_cache_by_every_setting(tmp_path):
    from course_lib.sim.randomize import Randomization

    wide = vla_renders.RenderSettings(looks=Randomization())
    assert vla_renders.shard_path(tmp_path, 0, wide) != vla_renders.shard_path(tmp_path, 0, vla_renders.RenderSettings())
    plain, varied = render_scenes(vla_renders.FRESH_SEED, 1), render_scenes(vla_renders.FRESH_SEED, 1, wide)
    assert not np.array_equal(plain.images, varied.images)


def test_every_scene_has_one_to_three_cubes_and_exact_labels(scenes):
    present = np.isfinite(scenes.cube_xy[..., 0])
    assert ((present.sum(axis=1) >= 1) & (present.sum(axis=1) <= 3)).all()
    assert not (scenes.in_bin & ~present).any()  # only a cube in the scene can be in the bin
    assert scenes.images.shape == (24, 96, 128, 3) and scenes.images.dtype == np.uint8
    assert (scenes.gripper_xyz[:, 2] > 0.0).all()  # the jaws stay above the table
    assert 0 < scenes.gripper_open.sum() < len(scenes)
    assert present[:, 2].any()  # green appears in the renders although no demonstration picks it


def test_a_shard_is_rendered_once_then_read_from_its_cache(small_shards, tmp_path, monkeypatch):
    first = load_shard(tmp_path, 2)
    assert len(first) == 16 and len(list(tmp_path.glob("*.npz"))) == 1
    monkeypatch.setattr(vla_renders, "render_scenes", lambda *a, **k: pytest.fail("rendered again"))
    np.testing.assert_array_equal(load_shard(tmp_path, 2).images, first.images)


def test_training_shards_never_reach_the_fresh_scenes():
    assert vla_renders.TRAIN_SEED >= vla_renders.FRESH_SEED + vla_renders.MAX_FRESH_SCENES  # shards count upwards
    assert VLMStageConfig(output_dir=Path("unused")).shard_for_step(0) == 0
    with pytest.raises(ValueError, match="1 to"):
        vla_renders.fresh_scenes(vla_renders.MAX_FRESH_SCENES + 1)


# ── Questions ───────────────────────────────────────────────────────────────────────────────


def test_each_question_is_answered_from_the_scene(scenes, processor):
    rng = np.random.default_rng(0)
    tokenizer = processor.tokenizer
    yes, no = (tokenizer(word, add_special_tokens=False).input_ids for word in (YES, NO))
    for index in range(len(scenes)):
        _, opened = scene_question(processor, scenes, index, "open", rng)
        assert opened[:-1] == (yes if scenes.gripper_open[index] else no)
        _, colours = scene_question(processor, scenes, index, "colours", rng)
        words = tokenizer.decode(colours[:-1]).split()
        assert words == [c for c, on in zip(("red", "blue", "green", "yellow", "purple"), scenes.on_table[index]) if on]
        _, where = scene_question(processor, scenes, index, "where", rng)
        assert len(where) == 3 and where[-1] == tokenizer.eos_token_id


def test_a_question_batch_learns_only_the_answers(scenes, processor):
    from course_lib.vla.vlm import model_images

    images = model_images(processor, scenes.images[:4])
    batch = scene_question_batch(processor, images, scenes, np.arange(4), np.random.default_rng(0),
                                 kinds=["where", "open", "gripper", "in_bin"])
    learned = (batch["labels"] != IGNORE_INDEX).sum(dim=1).tolist()
    assert learned == [3, 2, 3, 2]  # two number tokens or one word, then </s>


# ── The VLM stage run ───────────────────────────────────────────────────────────────────────


def vlm_config(output_dir: Path, **overrides) -> VLMStageConfig:
    settings = dict(model=TINY, steps=6, batch_size=4, eval_every=3, eval_scenes=6, warmup_steps=1,
                    render_cache=output_dir.parent / "renders")
    return VLMStageConfig(output_dir=output_dir, **{**settings, **overrides})


def test_the_vlm_stage_trains_measures_unseen_scenes_and_resumes(small_shards, tmp_path):
    first = train_vlm(vlm_config(tmp_path / "vlm", max_minutes=1e-9), progress=False)  # stops after one step
    assert first.stop_reason == "time_budget" and first.step == 1 and (first.best_dir / "model.safetensors").is_file()
    report = first.history[-1]
    assert report["scenes"] == 6 and set(report["where_mm_by_colour"]) == {"red", "blue", "green", "yellow", "purple"}
    assert 0 <= report["open_accuracy"] <= 1
    assert set(report["seeing_mm_by_target"]) == {"red", "blue", "green", "yellow", "purple", "gripper"}
    assert np.isfinite(report["seeing_mm_mean"]) and (tmp_path / "vlm" / "last" / "seeing_head.safetensors").is_file()
    saved_path = tmp_path / "vlm" / "vlm_config.json"
    saved = json.loads(saved_path.read_text())
    del saved["model"]["resnet_stride"], saved["number_l1_weight"]  # as saved before those settings existed
    saved_path.write_text(json.dumps(saved))
    resumed = train_vlm(vlm_config(tmp_path / "vlm"), progress=False)
    assert resumed.step == 6 and [h["step"] for h in resumed.history] == [1, 3, 6]
    with pytest.raises(ValueError, match="other settings"):
        train_vlm(vlm_config(tmp_path / "vlm", steps=6, lr=0.5), progress=False)


def test_a_run_saved_before_the_seeing_head_resumes_only_without_it(small_shards, tmp_path):
    train_vlm(vlm_config(tmp_path / "vlm", max_minutes=1e-9, seeing_weight=0.0), progress=False)
    saved_path = tmp_path / "vlm" / "vlm_config.json"
    saved = json.loads(saved_path.read_text())
    del saved["seeing_weight"]
    saved_path.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="seeing_weight"):
        train_vlm(vlm_config(tmp_path / "vlm"), progress=False)
    assert train_vlm(vlm_config(tmp_path / "vlm", seeing_weight=0.0), progress=False).step == 6


def test_the_tower_learns_alone_first_then_the_language_model_joins(small_shards, tmp_path):
    def saved_weights():
        model, _ = load_vlm(tmp_path / "vlm" / "last")
        return (model.model.language_model.layers[0].self_attn.q_proj.weight.clone(),
                next(model.model.vision_tower.parameters()).clone())

    one_step = vlm_config(tmp_path / "vlm", tower_steps=3, max_minutes=1e-9)  # each call trains one step
    first = train_vlm(one_step, progress=False)
    language_1, tower_1 = saved_weights()
    train_vlm(one_step, progress=False)
    language_2, tower_2 = saved_weights()
    assert torch.equal(language_1, language_2), "the language model must not move while the tower learns alone"
    assert not torch.equal(tower_1, tower_2)
    assert "seeing_mm_mean" in first.history[-1] and "where_mm_mean" not in first.history[-1]
    finished = train_vlm(vlm_config(tmp_path / "vlm", tower_steps=3), progress=False)
    assert not torch.equal(saved_weights()[0], language_2)
    assert [h["step"] for h in finished.history if "where_mm_mean" in h] == [6] and finished.best_step == 6


@pytest.mark.parametrize("settings, problem", [(dict(tower_steps=6), "below steps"),
                                                (dict(tower_steps=2, seeing_weight=0.0), "seeing_weight")])
def test_a_tower_phase_that_cannot_work_is_refused(tmp_path, settings, problem):
    with pytest.raises(ValueError, match=problem):
        vlm_config(tmp_path / "vlm", **settings)


def test_the_seeing_head_learns_from_present_targets_only(scenes):
    from course_lib.vla.seeing import TARGETS, SeeingHead, normalised_targets, seeing_loss, to_metres

    targets = normalised_targets(scenes, np.arange(len(scenes)))
    assert targets.shape == (len(scenes), len(TARGETS), 2)
    absent = ~np.isfinite(scenes.cube_xy[..., 0])
    assert absent.any() and torch.isnan(targets[:, :5, 0][torch.from_numpy(absent)]).all()
    assert np.allclose(to_metres(targets)[:, 5], scenes.gripper_xyz[:, :2], atol=1e-6)
    head = SeeingHead(8)
    loss = seeing_loss(head, torch.randn(len(scenes), 9, 8), targets)
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in head.parameters())


def test_pretraining_starts_from_the_vlm_stage_weights(small_shards, good_root, tmp_path):
    vlm = train_vlm(vlm_config(tmp_path / "vlm", steps=3), progress=False)
    vlm_model, _ = load_vlm(vlm.best_dir)
    config = VLATrainConfig(output_dir=tmp_path / "pretrain", regime="pretrain", dataset_roots=[good_root],
                            init_dir=vlm.best_dir, steps=1, batch_size=4, eval_every=1, warmup_steps=1,
                            lr=1e-9, max_val_frames=8, cache_dir=tmp_path / "frames")
    result = train_vla(config, progress=False)
    model = load_base(result.best_dir)[0]
    name = "model.vision_tower.timm_model.conv1.weight"
    torch.testing.assert_close(dict(model.named_parameters())[name], dict(vlm_model.named_parameters())[name],
                               atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="init_dir"):
        VLATrainConfig(output_dir=tmp_path / "x", regime="lora", dataset_roots=[good_root], base_dir=tmp_path,
                       init_dir=vlm.best_dir)


def test_a_first_layout_base_is_read_as_the_vit_it_is_and_an_unknown_layout_is_refused(tmp_path):
    vit = BaseModelConfig.tiny("vit")
    tokenizer = train_text_tokenizer(instruction_corpus())
    build_base_model(vit, tokenizer).save_pretrained(tmp_path)
    build_processor(vit, tokenizer).save_pretrained(tmp_path)
    old = vit.to_dict()
    del old["vision_tower"], old["resnet_channels"]
    (tmp_path / COURSE_FILE).write_text(json.dumps({"config": old, "metadata": {}}))  # no layout_version: layout 1
    assert load_model_config(tmp_path).vision_tower == "vit"
    (tmp_path / COURSE_FILE).write_text(json.dumps({"layout_version": 99, "config": old, "metadata": {}}))
    with pytest.raises(ValueError, match="layout 99.*--only record vlm pretrain"):
        load_base(tmp_path)


def test_a_frozen_resnet_keeps_its_batch_norm_statistics():
    model = build_base_model(TINY, train_text_tokenizer(instruction_corpus()))
    for parameter in model.model.vision_tower.parameters():
        parameter.requires_grad_(False)
    norm = model.model.vision_tower.timm_model.bn1
    before = norm.running_mean.clone()
    model.train()
    keep_frozen_norms_still(model)
    model.model.vision_tower(torch.randn(4, 3, TINY.image_size, TINY.image_size) * 3 + 1)
    torch.testing.assert_close(norm.running_mean, before)


# ── The OFT head ────────────────────────────────────────────────────────────────────────────


def test_an_oft_run_and_its_lora_fine_tune_act_in_one_pass(good_root, tmp_path):
    settings = dict(dataset_roots=[good_root], head="oft", model=TINY, steps=4, batch_size=4, eval_every=2,
                    warmup_steps=1, lr=3e-3, max_val_frames=8, cache_dir=tmp_path / "frames")
    base = train_vla(VLATrainConfig(output_dir=tmp_path / "oft", regime="pretrain", **settings), progress=False)
    assert (base.best_dir / "oft_head.safetensors").is_file() and np.isfinite(base.best_val_loss)
    lora = train_vla(VLATrainConfig(output_dir=tmp_path / "oft_lora", regime="lora", base_dir=base.best_dir,
                                    **settings), progress=False)
    policy = VLAPolicy.from_folder(lora.output_dir)
    assert policy.head is not None
    policy.reset(2)
    observations = {"front": np.zeros((2, 96, 128, 3), np.uint8), "state": np.zeros((2, 6), np.float32)}
    actions = policy.act(observations, ["pick the red cube and place it in the bin"] * 2)
    assert actions.shape == (2, 6) and np.isfinite(actions).all()
    assert policy.generation_calls == 1 and len(policy.queues[0]) == policy.chunk_size - 1


@pytest.fixture
def frames_with_cube_places(monkeypatch):
    """Datasets loaded as if recorded with privileged_state: each episode's cube at its own place."""
    from course_lib.vla import data

    real = data.load_frames

    def load_frames(*args, **kwargs):
        frames = real(*args, **kwargs)
        frames.cube_xy = np.stack([0.10 + 0.01 * frames.episode, 0.05 - 0.01 * frames.episode], 1).astype(np.float32)
        return frames

    monkeypatch.setattr(data, "load_frames", load_frames)


def test_a_look_first_head_starts_as_its_base_and_reads_the_models_own_answer(good_root, tmp_path,
                                                                             frames_with_cube_places, monkeypatch):
    from course_lib.vla import look_first
    from course_lib.vla.oft import OFTHead, with_cue

    head, hidden = OFTHead(8), torch.randn(3, 5, 8)
    grown = with_cue(head, 2)
    assert torch.allclose(grown(hidden, torch.randn(3, 2)), head(hidden), atol=1e-6), "a new cue changes nothing at first"
    with pytest.raises(ValueError, match="cue of 2"):
        grown(hidden)
    settings = dict(dataset_roots=[good_root], head="oft", model=TINY, steps=3, batch_size=4, eval_every=3,
                    warmup_steps=1, lr=3e-3, max_val_frames=8, cache_dir=tmp_path / "frames")
    base = train_vla(VLATrainConfig(output_dir=tmp_path / "oft", regime="pretrain", **settings), progress=False)
    looking = train_vla(VLATrainConfig(output_dir=tmp_path / "look", regime="full", base_dir=base.best_dir,
                                       look_first=True, **settings), progress=False)
    assert looking.val_where_mm, "a look-first fine-tune keeps answering where the cube is"
    asked = []
    monkeypatch.setattr(look_first, "ask_where", lambda model, processor, images, colours: asked.append(colours)
                        or np.zeros((len(colours), 2)))
    policy = VLAPolicy.from_folder(looking.output_dir)
    assert policy.head.cue_dim == 2
    policy.reset(2)
    observations = {"front": np.zeros((2, 96, 128, 3), np.uint8), "state": np.zeros((2, 6), np.float32)}
    actions = policy.act(observations, ["pick the red cube and place it in the bin",
                                        "pick the blue cube and place it in the bin"])
    assert asked == [["red", "blue"]] and np.isfinite(actions).all()
    with pytest.raises(ValueError, match="names no cube of a colour it knows"):
        policy.reset(1)
        policy.act({"front": observations["front"][:1], "state": observations["state"][:1]}, ["tidy the table"])


def test_look_first_needs_the_oft_head_and_recorded_cube_places(good_root, tmp_path):
    with pytest.raises(ValueError, match="--head oft"):
        VLATrainConfig(output_dir=tmp_path / "a", regime="pretrain", dataset_roots=[good_root], look_first=True)
    config = VLATrainConfig(output_dir=tmp_path / "b", regime="pretrain", dataset_roots=[good_root], head="oft",
                            look_first=True, model=TINY, steps=1, cache_dir=tmp_path / "frames")
    with pytest.raises(ValueError, match="privileged_state"):
        train_vla(config, progress=False)


# ── Proprioception ──────────────────────────────────────────────────────────────────────────


def test_state_dropout_hides_the_reading_behind_the_pad_token(processor):
    from course_lib.vla.action_tokenizer import ActionTokenizer
    from course_lib.vla.prompt import build_batch

    tok = ActionTokenizer(low=np.full(6, -90.0), high=np.full(6, 90.0), vocab_size=len(processor.tokenizer))
    images = np.zeros((2, TINY.image_size, TINY.image_size, 3), np.uint8)
    states = np.full((2, 6), 10.0)
    batch = build_batch(processor, tok, tok, images, ["pick the red cube and place it in the bin"] * 2, states,
                        hide_state=np.array([True, False]))
    first, last = tok.token_range
    is_state = lambda row: ((row >= first) & (row <= last)).sum().item()  # noqa: E731
    assert is_state(batch["input_ids"][0]) == 0 and is_state(batch["input_ids"][1]) == 6
    pad = processor.tokenizer.pad_token_id
    assert (batch["input_ids"][0] == pad).sum() - (batch["attention_mask"][0] == 0).sum() == 6
    with pytest.raises(ValueError, match="state_dropout"):
        VLATrainConfig(output_dir=Path("x"), regime="pretrain", dataset_roots=[Path("x")], state_dropout=1.5)


# ── The tower and the number loss ───────────────────────────────────────────────────────────


def test_every_image_token_of_the_tower_knows_its_cell():
    model = build_base_model(TINY, train_text_tokenizer(instruction_corpus())).eval()
    with torch.no_grad():
        cells = model.model.vision_tower(torch.zeros(1, 3, TINY.image_size, TINY.image_size),
                                         return_dict=True).last_hidden_state.flatten(2)[0].T  # (cells, channels)
    assert len(cells) == TINY.image_tokens == 4
    assert torch.cdist(cells, cells).fill_diagonal_(1.0).min() > 0.1  # a blank image, yet no two cells alike


def test_the_expected_bin_term_prefers_a_near_miss_to_a_far_one():
    from course_lib.vla.losses import expected_bin_l1

    first, last = 100, 355  # 256 number tokens; bin b is token last - b
    labels = torch.full((1, 2), -100)
    labels[0, 1] = last - 50  # the true answer: bin 50

    def loss_when_sure_of(bin_index: int) -> float:
        logits = torch.zeros(1, 2, 400)
        logits[0, 0, last - bin_index] = 30.0
        return expected_bin_l1(logits, labels, (first, last)).item()

    assert loss_when_sure_of(50) < 1e-3 < loss_when_sure_of(52) < loss_when_sure_of(120)
    assert expected_bin_l1(torch.zeros(1, 2, 400), torch.full((1, 2), -100), (first, last)).item() == 0.0


def test_the_renders_figure_writes_each_cube_and_the_model_error(scenes):
    from course_lib.vla.plots import plot_renders

    answers = np.nan_to_num(scenes.cube_xy[:4]) + 0.01
    figure = plot_renders(scenes, answers_xy=answers, n=4)
    titles = [axis.get_title() for axis in figure.axes if axis.get_title()]
    assert len(titles) == 4 and all("14 mm off" in title for title in titles)


def test_a_render_puts_the_arm_and_a_cube_exactly_where_it_says():
    from course_lib.sim import SO100Sim

    sim = SO100Sim()
    sim.reset(3, cube_color="red", cubes=("red", "blue"))
    pose = np.array([20.0, -10.0, 30.0, 60.0, 5.0, 50.0])
    sim.set_arm_pose(pose)
    np.testing.assert_allclose(sim.joint_positions(), pose, atol=1e-6)
    sim.put_in_bin("blue", (0.01, -0.01))
    sim.advance(0.2)  # it rests on the bin's floor, it does not fall through
    assert sim._cube_in_bin("blue") and not sim._cube_in_bin("red")
    sim.close()


def test_a_vlm_stage_on_whole_camera_frames_pretrains_a_policy_that_reads_them(small_shards, good_root, tmp_path):
    """image_width: the renders, the dataset frames and the policy's camera frames all keep their 3:4 shape."""
    wide = BaseModelConfig.from_dict({**TINY.to_dict(), "image_width": 96})
    vlm = train_vlm(vlm_config(tmp_path / "vlm", steps=2, model=wide), progress=False)
    assert load_model_config(vlm.best_dir) == wide and np.isfinite(vlm.history[-1]["seeing_mm_mean"])
    config = VLATrainConfig(output_dir=tmp_path / "pretrain", regime="pretrain", dataset_roots=[good_root],
                            init_dir=vlm.best_dir, steps=1, batch_size=4, eval_every=1, warmup_steps=1,
                            max_val_frames=8, cache_dir=tmp_path / "frames", head="oft")
    policy = VLAPolicy.from_folder(train_vla(config, progress=False).best_dir)
    assert policy.image_size == (64, 96)
    policy.reset(2)
    camera = {"front": np.zeros((2, 96, 128, 3), np.uint8), "state": np.zeros((2, 6), np.float32)}
    assert policy.act(camera, ["pick the red cube and place it in the bin"] * 2).shape == (2, 6)
