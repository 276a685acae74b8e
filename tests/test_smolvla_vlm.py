"""The SmolVLM stage: its questions and answers, the frames it sees, its run, and SmolVLA loading what it learnt."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dataset_fixtures import make_synthetic_dataset

from course_lib.smolvla.backbone import BackboneConfig, build_backbone
from course_lib.smolvla.questions import NONE_ANSWER, answer_text, parse_answer, pixel_values, question_batch
from course_lib.smolvla.vlm import SmolVLMStageConfig, train_smolvlm
from course_lib.vla import renders as vla_renders
from course_lib.vla.base import COLOURS
from course_lib.vla.renders import render_scenes

SMALL = BackboneConfig(image_size=64)
"""4×4 patches of 16 px, 4 image tokens after the pixel shuffle: seconds per run."""


@pytest.fixture(scope="module")
def scenes():
    return render_scenes(vla_renders.FRESH_SEED, 12)


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory):
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(build_backbone(tmp_path_factory.mktemp("backbone"), SMALL))


@pytest.fixture
def small_shards(monkeypatch):
    monkeypatch.setattr(vla_renders, "SHARD_SIZE", 16)


def stage(folder, **overrides) -> SmolVLMStageConfig:
    settings = dict(backbone=SMALL, steps=4, tower_steps=2, batch_size=4, eval_every=2, eval_scenes=4, threads=1,
                    warmup_steps=1)
    return SmolVLMStageConfig(output_dir=folder, **{**settings, **overrides})


def test_an_answer_names_the_place_to_the_centimetre_and_none_names_no_place():
    place = np.array([0.1234, -0.0567])
    assert answer_text(place) == " 22 14"  # centimetres from the table area's corner (-0.10, -0.20)
    assert np.abs(parse_answer(answer_text(place)) - place).max() <= 0.005
    assert answer_text(np.full(2, np.nan)) == NONE_ANSWER and np.isnan(parse_answer(NONE_ANSWER)).all()
    assert np.isnan(parse_answer("the cube is somewhere")).all()


def test_the_stage_sees_frames_padded_as_smolvla_pads_its_camera():
    frame = np.random.default_rng(0).integers(0, 256, size=(1, 96, 128, 3), dtype=np.uint8)
    pixels = pixel_values(frame, 128)
    assert pixels.shape == (1, 3, 128, 128)
    assert (pixels[0, :, :32] == -1).all()  # LeRobot's resize_with_pad pads at the top, black, then [-1, 1]
    expected = torch.from_numpy(frame[0]).permute(2, 0, 1).float() / 255 * 2 - 1
    assert torch.allclose(pixels[0, :, 32:], expected)


def test_a_question_batch_learns_only_the_answer_and_asks_about_absent_colours_too(scenes, tokenizer):
    rng = np.random.default_rng(0)
    batch = question_batch(tokenizer, SMALL.image_tokens, scenes, np.arange(len(scenes)).repeat(8), rng)
    answers = [tokenizer.decode([t for t in row if t != -100], skip_special_tokens=True) for row in batch["labels"]]
    assert NONE_ANSWER in answers and any(np.isfinite(parse_answer(a)).all() for a in answers)
    for ids, labels, mask in zip(batch["input_ids"], batch["labels"], batch["attention_mask"]):
        learnt = labels != -100
        assert learnt.any() and labels[-1] in (-100, tokenizer.eos_token_id)
        assert (ids[learnt] == labels[learnt]).all() and not mask[~mask.bool()].any()
        assert (ids == tokenizer.convert_tokens_to_ids("<image>")).sum() == SMALL.image_tokens


def test_the_stage_sees_first_then_answers_measures_unseen_scenes_and_resumes(small_shards, tmp_path):
    import json

    first = train_smolvlm(stage(tmp_path / "vlm", max_minutes=1e-9), progress=False)  # stops after one step
    assert first["stop_reason"] == "time_budget" and first["step"] == 1
    resumed = train_smolvlm(stage(tmp_path / "vlm"), progress=False)
    assert resumed["step"] == 4 and resumed["best_step"] in (2, 4)  # only steps that answered count
    history = json.loads((tmp_path / "vlm" / "vlm_progress.json").read_text())["history"]
    assert [h["step"] for h in history] == [1, 2, 4]
    assert "where_mm_mean" not in history[0] and np.isfinite(history[0]["seeing_mm_gripper"])  # the tower alone
    assert {f"where_mm_{c}" for c in COLOURS} <= set(history[2]) and 0 <= history[2]["none_right"] <= 1
    assert (tmp_path / "vlm" / "best" / "model.safetensors").is_file()
    with pytest.raises(ValueError, match="other settings"):
        train_smolvlm(stage(tmp_path / "vlm", lr=0.5), progress=False)


def test_smolvla_loads_what_the_stage_learnt_and_trains_it_in_float32_on_a_cpu(small_shards, tmp_path):
    from safetensors.torch import load_file

    from course_lib import train as training

    train_smolvlm(stage(tmp_path / "vlm"), progress=False)
    learnt = load_file(tmp_path / "vlm" / "best" / "model.safetensors")
    dataset = make_synthetic_dataset(tmp_path / "dataset", episodes_per_task=2, n_frames=32)
    options = {"vlm_model_name": str(tmp_path / "vlm" / "best"), "load_vlm_weights": True,
               "resize_imgs_with_padding": (64, 64)}
    config = training.preset("smoke", "smolvla", dataset, tmp_path / "run", features=training.CAMERA_FEATURES,
                             device="cpu", min_val_frames=10, steps=1, lr=1e-12, policy_options=options)
    training.train(config)
    from course_lib.evaluate.checkpoints import load_policy

    policy, _, _ = load_policy(tmp_path / "run" / "checkpoints" / "best" / "pretrained_model")
    assert {p.dtype for p in policy.parameters()} == {torch.float32}
    name = "model.vision_model.embeddings.patch_embedding.weight"
    loaded = policy.model.vlm_with_expert.vlm.state_dict()[name]
    assert torch.allclose(loaded, learnt[name].float(), rtol=1e-2, atol=1e-3)  # bfloat16 on the way in


def test_a_shipped_backbone_holds_the_runs_weights_settings_and_measurements(small_shards, tmp_path):
    import json

    from course_lib.smolvla.backbone import check_backbone, load_backbone_config
    from course_lib.smolvla.vlm import ship_backbone

    with pytest.raises(FileNotFoundError, match="course_lib.smolvla.vlm"):
        ship_backbone(tmp_path / "never_ran", tmp_path / "shipped")
    train_smolvlm(stage(tmp_path / "vlm"), progress=False)
    shipped = check_backbone(ship_backbone(tmp_path / "vlm", tmp_path / "shipped"))
    assert load_backbone_config(shipped) == SMALL
    weights = (tmp_path / "vlm" / "best" / "model.safetensors").read_bytes()
    assert (shipped / "model.safetensors").read_bytes() == weights
    settings = json.loads((shipped / "vlm_stage.json").read_text())
    assert settings["seed"] == 0 and [h["step"] for h in settings["history"]] == [2, 4]
    assert str(tmp_path) not in (shipped / "vlm_stage.json").read_text()  # no path of the machine it was made on
    assert "--tower-steps 2" in (shipped / "README.md").read_text()
