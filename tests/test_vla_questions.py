"""The base's "where is the <colour> cube?" questions: layout, labels, learning, and only in pretraining."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from course_lib.vla import data as vla_data
from course_lib.vla.checkpoints import CONFIG_FILE
from course_lib.vla.base import (BaseModelConfig, build_base_model, build_processor, instruction_corpus,
                                 train_text_tokenizer)
from course_lib.vla.data import VLAFrames
from course_lib.vla.prompt import IGNORE_INDEX
from course_lib.vla.questions import ask_where, build_question_batch, colour_of, position_tokenizer
from course_lib.vla.train import VLATrainConfig, train_vla

CONFIG = BaseModelConfig.tiny()


@pytest.fixture(scope="module")
def model_and_processor():
    tokenizer = train_text_tokenizer(instruction_corpus())
    return build_base_model(CONFIG, tokenizer), build_processor(CONFIG, tokenizer)


def test_the_colour_is_read_from_an_instruction_or_refused():
    assert colour_of("pick the purple cube and place it in the bin") == "purple"
    assert colour_of("grab the green block and drop it into the box") == "green"
    with pytest.raises(ValueError, match="colour"):
        colour_of("tidy up the table")


def test_only_the_two_position_tokens_and_the_end_are_learned(model_and_processor):
    _, processor = model_and_processor
    images = np.zeros((2, CONFIG.image_size, CONFIG.image_size, 3), np.uint8)
    batch = build_question_batch(processor, images, ["red", "blue"], np.array([[0.1, 0.05], [0.2, -0.1]]))
    learned = batch["labels"] != IGNORE_INDEX
    assert learned.sum(dim=1).tolist() == [3, 3]
    first, last = position_tokenizer(len(processor.tokenizer)).token_range
    answers = batch["labels"][learned].view(2, 3)
    assert ((answers[:, :2] >= first) & (answers[:, :2] <= last)).all()
    assert (answers[:, 2] == processor.tokenizer.eos_token_id).all()


def test_a_few_steps_teach_it_where_each_cube_is_from_the_image(model_and_processor):
    model, processor = model_and_processor
    torch.manual_seed(0)
    images = np.zeros((2, CONFIG.image_size, CONFIG.image_size, 3), np.uint8)
    images[0, :8, :8] = 255
    images[1, -8:, -8:] = 255
    positions = np.array([[0.0, -0.1], [0.2, 0.2]])
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    batch = build_question_batch(processor, images, ["red", "red"], positions)
    for _ in range(60):
        loss = model(**batch).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    answers = ask_where(model, processor, images, ["red", "red"])
    assert np.abs(answers - positions).max() < 0.01  # the same red cube, told apart only by the image


def _frames_with_positions(known: bool) -> VLAFrames:
    lengths, tasks = [12] * 4, ["pick the red cube and place it in the bin", "pick the blue cube and place it in the bin"] * 2
    n = sum(lengths)
    rng = np.random.default_rng(0)
    values = rng.uniform(-10, 10, (n, 6)).astype(np.float32)
    xy = rng.uniform(0.0, 0.2, (n, 2)).astype(np.float32) if known else None
    return VLAFrames(images=rng.integers(0, 256, (n, CONFIG.image_size, CONFIG.image_size, 3), dtype=np.uint8),
                     states=values, actions=values.copy(), episode=np.repeat(np.arange(4), lengths),
                     frame=np.concatenate([np.arange(k) for k in lengths]), tasks=tasks, cube_xy=xy)


@pytest.mark.parametrize("regime, known, weight, asked", [
    ("pretrain", True, 0.5, True), ("pretrain", True, 0.0, False), ("pretrain", False, 0.5, False),
    ("scratch", True, 0.5, False),
])
def test_questions_are_asked_in_pretraining_only_when_positions_are_known(tmp_path, monkeypatch, regime, known,
                                                                          weight, asked):
    monkeypatch.setattr(vla_data, "load_frames", lambda *args, **kwargs: _frames_with_positions(known))
    config = VLATrainConfig(output_dir=tmp_path / "run", regime=regime, dataset_roots=[tmp_path], model=CONFIG,
                            batch_size=4, steps=4, warmup_steps=1, eval_every=2, question_weight=weight,
                            val_fraction=0.5)
    result = train_vla(config, progress=False)
    assert bool(result.val_where_mm) is asked
    assert CONFIG_FILE in {p.name for p in (tmp_path / "run").iterdir()}
