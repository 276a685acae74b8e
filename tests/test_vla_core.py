"""course_lib.vla core: action tokens, the small LLaVA base, prompts, LoRA, quantization, decoding, hub guards."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from course_lib.vla import hub
from course_lib.vla.action_tokenizer import ActionTokenizer, load_tokenizers, save_tokenizers
from course_lib.vla.base import (
    IMAGE,
    BaseModelConfig,
    build_base_model,
    build_processor,
    count_parameters,
    instruction_corpus,
    load_base,
    load_model_config,
    parameter_report,
    save_base,
    train_text_tokenizer,
)
from course_lib.vla.inference import generate_action_tokens, generate_actions, predict_action
from course_lib.vla.lora import LoraSettings, add_lora, load_adapter, lora_report, merge_lora, save_adapter
from course_lib.vla.prompt import IGNORE_INDEX, build_batch, prompt_text
from course_lib.vla.quantize import footprint_mb, load_quantized, quantization_config

INSTRUCTION = "pick the red cube and place it in the bin"
CONFIG = BaseModelConfig.tiny()
SIZE = CONFIG.image_size


@pytest.fixture(scope="module")
def tokenizer():
    return train_text_tokenizer(instruction_corpus())


@pytest.fixture(scope="module")
def tokenizers(tokenizer):
    vocab = len(tokenizer)
    action_tok = ActionTokenizer(low=np.full(6, -90.0), high=np.full(6, 90.0), vocab_size=vocab)
    state_tok = ActionTokenizer(low=np.full(6, -100.0), high=np.full(6, 100.0), vocab_size=vocab)
    return action_tok, state_tok


@pytest.fixture(scope="module")
def processor(tokenizer):
    return build_processor(CONFIG, tokenizer)


@pytest.fixture()
def model(tokenizer):
    return build_base_model(CONFIG, tokenizer)


@pytest.fixture(scope="module")
def saved_folder(tmp_path_factory, tokenizer, processor, tokenizers):
    folder = tmp_path_factory.mktemp("base")
    save_base(folder, build_base_model(CONFIG, tokenizer), processor, *tokenizers, metadata={"seed": 0}, config=CONFIG)
    return folder


def frames(batch: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, SIZE, SIZE, 3), dtype=np.uint8)


def example_batch(processor, tokenizers, batch: int = 2, with_actions: bool = True):
    action_tok, state_tok = tokenizers
    rng = np.random.default_rng(1)
    actions = rng.uniform(-80, 80, (batch, 2, 6)) if with_actions else None
    instructions = [INSTRUCTION, "grab the blue block"][:batch]
    return build_batch(processor, state_tok, action_tok, frames(batch), instructions, rng.uniform(-50, 50, (batch, 6)), actions)


# --- action tokenizer -------------------------------------------------------------------------------------

def test_action_tokens_are_the_last_256_ids_and_bins_invert_exactly(tokenizer, tokenizers):
    action_tok, _ = tokenizers
    assert action_tok.token_range == (len(tokenizer) - 256, len(tokenizer) - 1)
    bins = np.arange(256)
    assert np.array_equal(action_tok.tokens_to_bins(action_tok.bins_to_tokens(bins)), bins)
    assert tokenizer.convert_ids_to_tokens(len(tokenizer) - 1) == "<act_0>"
    assert tokenizer.convert_tokens_to_ids(IMAGE) < action_tok.token_range[0]


def test_tokens_follow_openvlas_rule_exactly():
    """OpenVLA (prismatic/vla/action_tokenizer.py): 256 edges on [-1, 1], token = vocab - digitize, 255 centres."""
    vocab = 32000  # Llama 2's, as in openvla/openvla-7b
    tok = ActionTokenizer(low=-np.ones(6), high=np.ones(6), vocab_size=vocab)
    # by hand: edges[127] = -1/255 and edges[128] = +1/255, so 0 lies in interval 128 -> token 32000 - 128
    assert tok.encode(np.array([[0.0, -1.0, 1.0, 0.999, -0.999, 0.5]]))[0].tolist() == [31872, 31999, 31744, 31745,
                                                                                      31999, 31808]
    edges = np.linspace(-1, 1, 256)
    values = np.random.default_rng(0).uniform(-1, 1, (200, 6))
    assert np.array_equal(tok.encode(values), vocab - np.digitize(values, edges))
    centres = (edges[:-1] + edges[1:]) / 2
    tokens = tok.encode(values)
    assert np.allclose(tok.decode(tokens), centres[np.clip(vocab - tokens - 1, 0, 254)])
    assert tok.decode(np.full((1, 6), vocab - 256))[0, 0] == centres[-1]  # +1 decodes to the last centre


def test_round_trip_within_half_a_bin_and_clipping_is_counted():
    tok = ActionTokenizer(low=np.zeros(6), high=np.full(6, 100.0), vocab_size=1000)
    values = np.random.default_rng(0).uniform(0, 100, (50, 6))
    assert np.all(np.abs(tok.decode(tok.encode(values)) - values) <= tok.bin_width / 2 + 1e-9)
    assert tok.clipped_count == 0
    out_of_range = np.array([[-10.0, 50, 50, 50, 50, 150.0]])
    ids = tok.encode(out_of_range)
    assert tok.clipped_count == 2
    assert ids[0, 0] == tok.token_range[1] and ids[0, 5] == tok.token_range[0]
    tok.reset_clipped_count()
    assert tok.clipped_count == 0


def test_bad_input_raises_clear_errors():
    tok = ActionTokenizer(low=np.zeros(6), high=np.ones(6), vocab_size=1000)
    with pytest.raises(ValueError, match="NaN"):
        tok.encode(np.full((1, 6), np.nan))
    with pytest.raises(ValueError, match="6 dimensions"):
        tok.encode(np.zeros((1, 5)))
    with pytest.raises(ValueError, match="not action tokens"):
        tok.decode(np.zeros((1, 6), dtype=np.int64))


def test_constant_dimension_is_widened_and_stats_round_trip(tmp_path):
    tok = ActionTokenizer.from_stats({"q01": [1.0] * 6, "q99": [1.0] * 6}, vocab_size=1000)
    assert np.all(tok.high > tok.low)
    assert np.isfinite(tok.decode(tok.encode(np.ones((1, 6))))).all()
    save_tokenizers(tmp_path, tok, tok)
    saved = json.loads((tmp_path / "action_tokenizer.json").read_text())
    assert np.array_equal(ActionTokenizer.from_stats(saved, vocab_size=1000).high, tok.high)  # LeRobot's q01/q99
    loaded, _ = load_tokenizers(tmp_path)
    assert np.array_equal(loaded.low, tok.low) and np.array_equal(loaded.high, tok.high)


def test_statistics_saved_under_the_earlier_names_still_load(tmp_path):
    path = tmp_path / "action_tokenizer.json"
    path.write_text(json.dumps({"low": [0.0] * 6, "high": [2.0] * 6, "vocab_size": 1000, "n_bins": 256}))
    loaded = ActionTokenizer.load(path)
    assert np.array_equal(loaded.low, np.zeros(6)) and np.array_equal(loaded.high, np.full(6, 2.0))


def test_missing_statistics_say_how_to_recompute(tmp_path):
    with pytest.raises(FileNotFoundError, match="beside the model.*q01/q99"):
        ActionTokenizer.load(tmp_path / "action_tokenizer.json")


# --- base model -----------------------------------------------------------------------------------------

def test_tokenizer_is_deterministic_and_splits_unknown_words(tokenizer):
    again = train_text_tokenizer(instruction_corpus())
    assert again.get_vocab() == tokenizer.get_vocab()
    assert len(tokenizer.tokenize("seize the magenta sphere")) > 4


@pytest.mark.parametrize("instruction", ["pick the grün cube", "pick the 绿色 cube", "café ✓"])
def test_letters_outside_ascii_survive_tokenization(tokenizer, instruction):
    ids = tokenizer(instruction, add_special_tokens=False).input_ids
    assert tokenizer.decode(ids) == instruction


def test_config_json_round_trip():
    assert BaseModelConfig.from_dict(json.loads(json.dumps(CONFIG.to_dict()))) == CONFIG


def test_save_load_gives_identical_logits(saved_folder, processor, tokenizers):
    model, reloaded_processor, action_tok, _ = load_base(saved_folder)
    original = build_base_model(CONFIG, processor.tokenizer)
    batch = example_batch(processor, tokenizers)
    with torch.no_grad():
        assert torch.equal(original(**batch).logits, model(**batch).logits)
    assert load_model_config(saved_folder) == CONFIG
    assert action_tok.token_range == tokenizers[0].token_range
    assert not list(saved_folder.glob("*.bin")), "weights must be safetensors, never pickle"


def test_reloaded_processor_expands_the_image_token(saved_folder):
    _, reloaded, _, _ = load_base(saved_folder)
    encoded = reloaded(images=list(frames(1)), text=[f"{IMAGE}In:"], return_tensors="pt")
    image_id = reloaded.tokenizer.convert_tokens_to_ids(IMAGE)
    assert int((encoded.input_ids == image_id).sum()) == CONFIG.image_tokens


def test_missing_folder_names_how_to_rebuild(tmp_path):
    with pytest.raises(FileNotFoundError, match="course_lib.vla.study"):
        load_base(tmp_path / "nowhere")


def test_parameter_report_format(model):
    trainable, total = count_parameters(model)
    assert trainable == total > 0
    assert parameter_report(model) == f"trainable params: {total:,} || all params: {total:,} || trainable%: 100.00"


# --- prompt and batches ---------------------------------------------------------------------------------

def test_labels_only_on_action_tokens_and_eos(processor, tokenizers):
    action_tok, _ = tokenizers
    batch = example_batch(processor, tokenizers)
    labels = batch["labels"]
    learned = labels[labels != IGNORE_INDEX].view(2, -1)
    first, last = action_tok.token_range
    assert learned.shape == (2, 2 * 6 + 1)
    assert ((learned[:, :-1] >= first) & (learned[:, :-1] <= last)).all()
    assert (learned[:, -1] == processor.tokenizer.eos_token_id).all()
    assert (batch["attention_mask"][:, -1] == 1).all(), "padding must be on the left"


def test_fast_batch_equals_the_generic_processor(processor, tokenizers):
    action_tok, state_tok = tokenizers
    images, states = frames(2), np.array([[0.0] * 6, [10.0] * 6])
    instructions = [INSTRUCTION, "grab the blue block"]
    fast = build_batch(processor, state_tok, action_tok, images, instructions, states)
    texts = [prompt_text(processor, text, state_tok.encode(state)) for text, state in zip(instructions, states)]
    reference = processor(images=list(images), text=texts, return_tensors="pt", padding=True)
    assert torch.equal(fast["input_ids"], reference.input_ids)
    assert torch.equal(fast["attention_mask"], reference.attention_mask)
    assert torch.allclose(fast["pixel_values"], reference.pixel_values, atol=1e-5)


def test_too_long_instruction_and_wrong_image_size_raise(processor, tokenizers):
    action_tok, state_tok = tokenizers
    long_instruction = " ".join(["pick the red cube"] * 30)
    with pytest.raises(ValueError, match="max_text_tokens=64"):
        build_batch(processor, state_tok, action_tok, frames(1), [long_instruction], np.zeros((1, 6)))
    with pytest.raises(ValueError, match="resize_frames"):
        build_batch(processor, state_tok, action_tok, np.zeros((1, 96, 128, 3), np.uint8), [INSTRUCTION], np.zeros((1, 6)))


@pytest.mark.parametrize("bad, fix", [
    (np.zeros((1, 32, 32, 3), np.float32), r"uint8 0-255"),
    (np.zeros((1, 32, 32, 3), np.uint16), r"frames >> 8"),
    (np.zeros((1, 32, 32), np.uint8), r"grayscale"),
    (np.zeros((1, 3, 32, 32), np.uint8), r"transpose"),
    (np.zeros((32, 32, 3), np.uint8), r"frames\[None\]"),
    (np.full((1, 32, 32, 3), np.nan, np.float32), r"NaN"),
])
def test_each_malformed_frame_is_told_its_own_fix(processor, tokenizers, bad, fix):
    from course_lib.vla.data import resize_frames
    from course_lib.vla.prompt import pixel_values_from_frames

    for convert in (lambda frames: resize_frames(frames, 32), lambda frames: pixel_values_from_frames(processor, frames)):
        with pytest.raises(ValueError, match=fix) as error:
            convert(bad)
        assert "resize_frames." not in str(error.value)  # never sent to the function that refuses them too


# --- decoding -------------------------------------------------------------------------------------------

def test_cached_and_uncached_decoding_give_identical_tokens(model, processor, tokenizers):
    batch = example_batch(processor, tokenizers, with_actions=False)
    cached = generate_action_tokens(model, batch, tokenizers[0], 12, use_cache=True)
    uncached = generate_action_tokens(model, batch, tokenizers[0], 12, use_cache=False)
    assert torch.equal(cached, uncached)


def test_generate_actions_shape_range_and_state_checks(model, processor, tokenizers):
    action_tok, state_tok = tokenizers
    actions = generate_actions(model, processor, state_tok, action_tok, frames(3), [INSTRUCTION] * 3, np.zeros((3, 6)), chunk_size=2)
    assert actions.shape == (3, 2, 6)
    assert np.all((actions >= action_tok.low) & (actions <= action_tok.high))
    state_tok.reset_clipped_count()
    single = predict_action(model, processor, state_tok, action_tok, frames(1)[0], INSTRUCTION, np.full(6, 500.0))
    assert single.shape == (1, 6) and state_tok.clipped_count == 6
    with pytest.raises(ValueError, match="NaN"):
        predict_action(model, processor, state_tok, action_tok, frames(1)[0], INSTRUCTION, np.full(6, np.nan))


def test_the_image_matters_after_a_few_dozen_steps(model, processor):
    """Two images, same prompt, different targets: the trained model must answer by looking."""
    torch.manual_seed(0)
    tok = ActionTokenizer(low=-np.ones(6), high=np.ones(6), vocab_size=len(processor.tokenizer))
    images = np.stack([np.zeros((SIZE, SIZE, 3), np.uint8), np.full((SIZE, SIZE, 3), 255, np.uint8)])
    targets = np.stack([np.full((1, 6), -0.8), np.full((1, 6), 0.8)])
    batch = build_batch(processor, tok, tok, images, [INSTRUCTION] * 2, np.zeros((2, 6)), targets)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(40):
        optimizer.zero_grad()
        model(**batch).loss.backward()
        optimizer.step()
    model.eval()
    prompt = build_batch(processor, tok, tok, images, [INSTRUCTION] * 2, np.zeros((2, 6)))
    tokens = generate_action_tokens(model, prompt, tok, 6)
    assert torch.equal(tokens, torch.from_numpy(tok.encode(targets[:, 0])))


# --- LoRA -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("targets", ["attention", "all-linear"])
def test_lora_only_in_the_language_model(model, targets):
    peft_model = add_lora(model, LoraSettings(targets=targets))
    adapted = [name for name, module in peft_model.named_modules() if hasattr(module, "lora_A") and module.lora_A]
    assert adapted and all("language_model" in name for name in adapted)
    trainable = [name for name, p in peft_model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in name for name in trainable)
    expected_kinds = 4 if targets == "attention" else 7
    r, hidden, inner = 16, CONFIG.text_hidden, CONFIG.text_intermediate
    attention = 4 * r * (hidden + hidden)
    mlp = 2 * r * (hidden + inner) + r * (inner + hidden)
    per_layer = attention if targets == "attention" else attention + mlp
    assert count_parameters(peft_model)[0] == per_layer * CONFIG.text_layers
    assert len({name.rsplit(".", 1)[-1] for name in adapted}) == expected_kinds
    assert "vision tower: 0" in lora_report(peft_model)


def test_adapter_on_the_wrong_base_is_refused(tmp_path, tokenizer, model):
    peft_model = add_lora(model, LoraSettings())
    save_adapter(peft_model, tmp_path)
    other_base = build_base_model(BaseModelConfig.from_dict({**CONFIG.to_dict(), "seed": 1}), tokenizer)
    with pytest.raises(ValueError, match="trained on base"):
        load_adapter(other_base, tmp_path)
    assert load_adapter(build_base_model(CONFIG, tokenizer), tmp_path) is not None


def test_an_adapter_refuses_a_base_that_differs_in_one_transformer_layer(tmp_path, tokenizer):
    save_adapter(add_lora(build_base_model(CONFIG, tokenizer), LoraSettings()), tmp_path)
    other = build_base_model(CONFIG, tokenizer)
    with torch.no_grad():
        other.model.language_model.layers[-1].mlp.down_proj.weight.mul_(1.5)  # embeddings and tower unchanged
    with pytest.raises(ValueError, match="down_proj"):
        load_adapter(other, tmp_path)


def test_merged_lora_gives_identical_outputs(model, processor, tokenizers):
    peft_model = add_lora(model, LoraSettings(dropout=0.0))
    with torch.no_grad():
        for name, parameter in peft_model.named_parameters():
            if "lora_B" in name:
                parameter.normal_(std=0.5)  # B starts at zero; make the adapter actually change outputs
    batch = example_batch(processor, tokenizers, with_actions=False)
    peft_model.eval()
    with torch.no_grad():
        adapted_logits = peft_model(**batch).logits
    adapted_tokens = generate_action_tokens(peft_model, batch, tokenizers[0], 6)
    merged = merge_lora(peft_model)
    with torch.no_grad():
        assert torch.allclose(merged(**batch).logits, adapted_logits, atol=1e-5)
    assert torch.equal(generate_action_tokens(merged, batch, tokenizers[0], 6), adapted_tokens)


# --- quantization ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("bits", [8, 4])
def test_quantized_loading_is_smaller_and_still_decodes(saved_folder, processor, tokenizers, bits):
    full, _, action_tok, state_tok = load_base(saved_folder)
    quantized = load_quantized(saved_folder, bits)
    assert footprint_mb(quantized) < footprint_mb(full)
    assert "Linear" in type(quantized.model.language_model.layers[0].self_attn.q_proj).__name__
    assert type(quantized.model.language_model.layers[0].self_attn.q_proj).__module__.startswith("bitsandbytes")
    assert type(quantized.lm_head) is torch.nn.Linear
    actions = generate_actions(quantized, processor, state_tok, action_tok, frames(1), [INSTRUCTION], np.zeros((1, 6)), 1)
    assert actions.shape == (1, 1, 6)


def test_unsupported_bits_raise():
    with pytest.raises(ValueError, match="use 8"):
        quantization_config(3)


# --- the real OpenVLA path: guards only (no network, no GPU) ---------------------------------------------

def test_hub_refuses_new_transformers():
    with pytest.raises(RuntimeError, match="openvla/openvla#346"):
        hub.check_transformers("5.5.4")
    hub.check_transformers("4.40.1")


def test_hub_refuses_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(hub, "check_transformers", lambda: None)
    with pytest.raises(RuntimeError, match="GB"):
        hub.load_openvla(bits=4, device="cuda")


def test_hub_refuses_offline_without_local_copy(monkeypatch):
    monkeypatch.setattr(hub, "check_transformers", lambda: None)
    monkeypatch.setattr(hub, "check_cuda", lambda bits, device: None)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(RuntimeError, match="15 GB"):
        hub.load_openvla()


def test_hub_unknown_unnorm_key_lists_the_choices():
    class FakeOpenVLA:
        norm_stats = {"bridge_orig": {}, "fractal20220817_data": {}}

    with pytest.raises(ValueError, match="bridge_orig"):
        hub.check_unnorm_key(FakeOpenVLA(), "so100")


@pytest.mark.parametrize("load", ["load_base", "from_folder"])
def test_a_hub_id_is_told_where_hub_models_load(load):
    from course_lib.vla.base import load_base
    from course_lib.vla.policy import VLAPolicy

    loader = load_base if load == "load_base" else VLAPolicy.from_folder
    with pytest.raises(FileNotFoundError, match="Hub id.*load_openvla") as error:
        loader("openvla/openvla-7b")
    assert "rebuild" not in str(error.value)


def test_load_quantized_without_bits_points_at_full_precision(tmp_path):
    from course_lib.vla.quantize import load_quantized

    with pytest.raises(ValueError, match="load_base"):
        load_quantized(tmp_path, None)


def test_a_resnet_base_can_keep_the_cameras_frames_whole(tmp_path, tokenizer, tokenizers):
    """image_width: the 96 x 128 camera frame is not squeezed to a square; the ResNet gives a wider grid (ACT's)."""
    from course_lib.vla.data import resize_frames
    from course_lib.vla.prompt import model_image_shape

    wide = BaseModelConfig.from_dict({**CONFIG.to_dict(), "image_width": 96})  # 64 x 96 pixels: 2 x 3 cells
    assert wide.image_shape == (64, 96) and wide.image_tokens == 6
    assert BaseModelConfig.from_dict(json.loads(json.dumps(wide.to_dict()))) == wide
    processor = build_processor(wide, tokenizer)
    folder = save_base(tmp_path / "wide", build_base_model(wide, tokenizer), processor, *tokenizers,
                       metadata={"seed": 0}, config=wide)
    model, reloaded, action_tok, state_tok = load_base(folder)
    assert load_model_config(folder) == wide and model_image_shape(reloaded) == (64, 96)
    camera = np.random.default_rng(0).integers(0, 256, (2, 96, 128, 3), dtype=np.uint8)
    images = resize_frames(camera, model_image_shape(reloaded))
    assert images.shape == (2, 64, 96, 3)
    encoded = reloaded(images=list(images), text=[f"{IMAGE}In:"] * 2, return_tensors="pt")
    assert int((encoded.input_ids[0] == reloaded.tokenizer.convert_tokens_to_ids(IMAGE)).sum()) == 6
    actions = generate_actions(model, reloaded, state_tok, action_tok, images, [INSTRUCTION] * 2, np.zeros((2, 6)),
                               chunk_size=2)
    assert actions.shape == (2, 2, 6)
    with pytest.raises(ValueError, match="pass the BaseModelConfig"):
        save_base(tmp_path / "unknown", model, reloaded, action_tok, state_tok, metadata={})  # sizes not readable
    with pytest.raises(ValueError, match="vit tower takes square images"):
        BaseModelConfig(vision_tower="vit", image_size=32, patch_size=8, image_width=48)
    with pytest.raises(ValueError, match="image_width=100 is not a multiple"):
        BaseModelConfig.from_dict({**CONFIG.to_dict(), "image_width": 100})
