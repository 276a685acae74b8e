"""A small LLaVA-style vision-language model, built from configs and saved like any Hugging Face model.

There is no model hub in the course, so instead of downloading ``openvla/openvla-7b`` (a Llama-2 7B with
SigLIP+DINOv2 vision towers) we assemble the same *shape* of model at toy size: a vision tower, a
two-layer projector and a Llama language model. Because it is a standard transformers model, the same
``from_pretrained`` / PEFT / bitsandbytes calls that work on the 7B model work on it.

Two vision towers, chosen by :attr:`BaseModelConfig.vision_tower`:

* ``"resnet"`` (the default): a narrow ResNet-18 (timm's, with pixel coordinates in and a position code out:
  :mod:`course_lib.vla.towers`) wired by transformers' ``FastVlmForConditionalGeneration`` (its tower is any
  timm model). Each cell of the last feature map is one image token: a 96-pixel image gives a 3 x 3 grid.
  Convolutions share weights across the image, so a cube learnt in one place is recognised in every other.
* ``"vit"``: a SigLIP vision transformer wired by ``LlavaForConditionalGeneration`` (one token per patch), the
  shape of OpenVLA's and SmolVLM's towers. Trained from scratch on a few hundred scenes it memorised them.

The text tokenizer is a byte-level BPE trained on the course's instructions; the 256 action tokens are
appended at the very end of its vocabulary so that OpenVLA's rule ``token = vocab_size - 1 - bin`` lands
on them (see :mod:`course_lib.vla.action_tokenizer`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    AutoModelForImageTextToText,
    AutoProcessor,
    FastVlmConfig,
    FastVlmForConditionalGeneration,
    LlamaConfig,
    LlavaConfig,
    LlavaForConditionalGeneration,
    LlavaProcessor,
    PreTrainedModel,
    PreTrainedTokenizerFast,
    SiglipImageProcessor,
    SiglipVisionConfig,
    TimmWrapperConfig,
)

from transformers.utils import logging as transformers_logging

from course_lib.vla import towers
from course_lib.vla.action_tokenizer import ActionTokenizer, load_tokenizers, save_tokenizers

# A few-MB model loads from local disk in milliseconds; transformers' "Loading weights" bar would print
# a line per load (a notebook loads the base, its 8- and 4-bit versions and every policy).
transformers_logging.disable_progress_bar()

PAD, BOS, EOS, IMAGE = "<pad>", "<s>", "</s>", "<image>"
N_ACTION_TOKENS = 256
TEXT_VOCAB = 420
"""Most text tokens: the 4 special ones, all 256 byte symbols, and the merges the course's prompts allow (about 150)."""
COURSE_FILE = "course_vla.json"
COLOURS = ("red", "blue", "green", "yellow", "purple")  # course_lib.sim.scene.CUBE_COLORS, without importing MuJoCo
EXTRA_COLOURS = ("orange", "pink", "white", "black")
LM_HEAD_STD = 0.1  # with std 0.02 a tiny frozen head gives near-uniform logits and the loss stalls
REBUILD_HINT = ("rebuild it with `python -m course_lib.vla.study --only record vlm pretrain` (or ensure_base(config, "
                "rebuild=True) in notebook 04b)")
LAYOUT_VERSION = 2
"""Bumped when a saved base changes meaning: 2 = a choice of vision tower (1: always the SigLIP ViT)."""
VISION_TOWERS = ("resnet", "vit")
IMAGE_WIDTH_HELP = "ResNet tower: image width in pixels (128 keeps the 96 x 128 camera frames whole); default square"
RESNET_STRIDES = (32, 16)
"""A ResNet halves the image five times: one token per 32 x 32 pixels; 16 dilates the last stage instead."""


def action_token_name(bin_index: int) -> str:
    """Name of the token for ``bin_index``: ``<act_0>`` is bin 0, i.e. the lowest value of a dimension."""
    return f"<act_{bin_index}>"


@dataclass
class BaseModelConfig:
    """Sizes of the small base model. The defaults give a few million parameters, trainable on a CPU."""

    vision_tower: str = "resnet"
    """``"resnet"`` (timm ResNet-18, narrowed by ``resnet_channels``) or ``"vit"`` (SigLIP); see the module doc."""
    image_size: int = 96
    """Height of the model's input image (and its width unless ``image_width`` says otherwise)."""
    image_width: int | None = None
    """``None``: square images. 128 with ``image_size=96`` keeps the cameras' 96 x 128 frames whole (the ResNet
    then gives ACT's 3 x 4 grid of tokens) instead of squeezing them to a square; the ResNet tower only."""
    resnet_channels: tuple[int, ...] = (32, 64, 128, 256)
    """Widths of the ResNet's four stages: half of ResNet-18's, 2.8 M parameters, 195 ms for a forward and
    backward pass of 16 images on one core (the full widths: 11.2 M, 570 ms)."""
    resnet_stride: int = 32
    """Pixels per image token: 32 (3 x 3 tokens at 96 pixels) or 16 (6 x 6, timm's ``output_stride``)."""
    patch_size: int = 12
    """ViT only: 12-pixel patches, 64 image tokens. With 8 (144 tokens) a training step took 1.5 s on one core."""
    vision_hidden: int = 128
    vision_layers: int = 3
    vision_heads: int = 4
    text_hidden: int = 128
    text_layers: int = 4
    text_heads: int = 4
    text_intermediate: int = 256
    max_text_tokens: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        self.resnet_channels = tuple(self.resnet_channels)
        if self.resnet_stride not in RESNET_STRIDES:
            raise ValueError(f"resnet_stride={self.resnet_stride} is not one of {RESNET_STRIDES}.")
        if self.vision_tower not in VISION_TOWERS:
            raise ValueError(f"vision_tower={self.vision_tower!r} is unknown; choose one of {', '.join(VISION_TOWERS)}.")
        if self.vision_tower == "vit" and self.image_width not in (None, self.image_size):
            raise ValueError(f"the vit tower takes square images (SigLIP's position table is square): drop "
                             f"image_width={self.image_width}, or use vision_tower='resnet'")
        for name, pixels in (("image_size", self.image_size), ("image_width", self.image_shape[1])):
            if pixels % self.token_stride:
                raise ValueError(f"{name}={pixels} is not a multiple of the {self.vision_tower} tower's "
                                 f"{self.token_stride}-pixel token stride; use "
                                 f"{self.token_stride * max(1, pixels // self.token_stride)}.")

    @classmethod
    def tiny(cls, vision_tower: str = "resnet") -> BaseModelConfig:
        """A model of a few hundred thousand parameters for tests and smoke runs (seconds, not minutes)."""
        # text widths stay multiples of 64: bitsandbytes' 4-bit CPU kernel quantizes in blocks of 64 inputs
        return cls(vision_tower=vision_tower, image_size=64 if vision_tower == "resnet" else 32,
                   resnet_channels=(8, 16, 16, 32), patch_size=8, vision_hidden=32, vision_layers=1, vision_heads=2,
                   text_hidden=64, text_layers=1, text_heads=2, text_intermediate=128)

    @property
    def token_stride(self) -> int:
        """Pixels per image token along each side: the ResNet's stride or the ViT's patch."""
        return self.resnet_stride if self.vision_tower == "resnet" else self.patch_size

    @property
    def image_shape(self) -> tuple[int, int]:
        """``(height, width)`` of the model's input image."""
        return self.image_size, self.image_width or self.image_size

    @property
    def image_tokens(self) -> int:
        """How many ``<image>`` positions one image occupies: one per feature-map cell or patch."""
        height, width = self.image_shape
        return (height // self.token_stride) * (width // self.token_stride)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> BaseModelConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{key: value for key, value in data.items() if key in known})


def instruction_corpus() -> list[str]:
    """Text the tokenizer is trained on: every task instruction plus words a paraphrase may use.

    Training the BPE on paraphrase vocabulary too means an evaluation can say "grab the green block and
    drop it into the box" without every word shattering into single bytes.
    """
    sentences = [f"pick the {colour} cube and place it in the bin" for colour in COLOURS]
    verbs = ("pick", "take", "grab", "pick up", "move")
    places = ("put", "drop", "place", "move")
    nouns = ("cube", "block")
    containers = ("bin", "box", "container")
    for colour in COLOURS + EXTRA_COLOURS:
        for verb in verbs:
            for noun in nouns:
                for place, preposition, container in zip(places, ("into", "in", "into", "in"), containers * 2):
                    sentences.append(f"{verb} the {colour} {noun} and {place} it {preposition} the {container}")
        sentences.append(f"{colour} a {colour} cube the {colour} block")
    sentences.append("In: What action should the robot take to ?\nState: \nOut:")
    sentences += [f"In: Where is the {colour} cube?\nOut:" for colour in COLOURS]
    sentences += [f"In: Is the {colour} cube in the bin?\nOut: yes no" for colour in COLOURS]
    sentences += ["In: Which cubes are on the table?\nOut:" + "".join(f" {c}" for c in COLOURS),
                  "In: Where is the gripper?\nOut:", "In: Is the gripper open?\nOut: yes no"]
    return sentences


def train_text_tokenizer(corpus: list[str], vocab_size: int = TEXT_VOCAB) -> PreTrainedTokenizerFast:
    """Train a byte-level BPE (``vocab_size`` text tokens) and append the 256 action tokens at the end.

    Byte-level means no word is ever "unknown": a new word splits into smaller known pieces (down to single
    bytes, so a letter outside ASCII is kept as its UTF-8 bytes). ``len(tokenizer)`` is ``vocab_size + 256`` at most and is the model's vocabulary size.
    Training is deterministic for a given corpus.
    """
    specials = [PAD, BOS, EOS, IMAGE]
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    # All 256 byte symbols, not only those in the corpus: then "grün" or "绿色" split into bytes the model
    # has embeddings for, instead of losing the letters the corpus never showed.
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tokenizer.train_from_iterator(corpus, trainer=trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token=PAD, bos_token=BOS, eos_token=EOS,
                                   extra_special_tokens={"image_token": IMAGE})
    # Reverse order: the last id is <act_0>, so token vocab_size-1-b is named <act_b> (bin b).
    fast.add_tokens([action_token_name(b) for b in reversed(range(N_ACTION_TOKENS))], special_tokens=True)
    fast.padding_side = "left"
    return fast


def build_base_model(config: BaseModelConfig, tokenizer: PreTrainedTokenizerFast) -> LlavaForConditionalGeneration:
    """A randomly initialised LLaVA (SigLIP vision tower + projector + Llama) sized by ``config``."""
    torch.manual_seed(config.seed)
    vocab_size = len(tokenizer)
    text_config = LlamaConfig(
        vocab_size=vocab_size, hidden_size=config.text_hidden, intermediate_size=config.text_intermediate,
        num_hidden_layers=config.text_layers, num_attention_heads=config.text_heads,
        num_key_value_heads=config.text_heads, max_position_embeddings=1024, tie_word_embeddings=False,
        pad_token_id=tokenizer.pad_token_id, bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
    )
    common = dict(text_config=text_config, image_token_id=tokenizer.convert_tokens_to_ids(IMAGE),
                  image_seq_length=config.image_tokens, vision_feature_select_strategy="full", vision_feature_layer=-1,
                  projector_hidden_act="gelu", tie_word_embeddings=False)
    if config.vision_tower == "resnet":
        model_config = FastVlmConfig(vision_config=resnet_tower_config(config), **common)
        model_class = FastVlmForConditionalGeneration
    else:
        model_config = LlavaConfig(vision_config=siglip_tower_config(config), **common)
        model_class = LlavaForConditionalGeneration
    for name in ("pad_token_id", "bos_token_id", "eos_token_id"):
        setattr(model_config, name, getattr(tokenizer, name))
    model = model_class(model_config)
    torch.nn.init.normal_(model.lm_head.weight, std=LM_HEAD_STD)
    model.generation_config.pad_token_id = tokenizer.pad_token_id
    model.generation_config.eos_token_id = tokenizer.eos_token_id
    model.generation_config.bos_token_id = tokenizer.bos_token_id
    return model.eval()


def resnet_tower_config(config: BaseModelConfig) -> TimmWrapperConfig:
    """The course's coordinate ResNet-18 with the stage widths of ``config``; its last feature map is the image tokens."""
    model_args = {"channels": list(config.resnet_channels), "output_stride": config.resnet_stride}
    return TimmWrapperConfig(architecture=towers.ARCHITECTURE, model_args=model_args,
                             hidden_size=config.resnet_channels[-1], do_pooling=False, num_labels=0)


def siglip_tower_config(config: BaseModelConfig) -> SiglipVisionConfig:
    return SiglipVisionConfig(
        hidden_size=config.vision_hidden, intermediate_size=4 * config.vision_hidden,
        num_hidden_layers=config.vision_layers, num_attention_heads=config.vision_heads,
        image_size=config.image_size, patch_size=config.patch_size,
        vision_use_head=False,  # LLaVA reads the patch features; SigLIP's pooling head would be dead weight
    )


def build_processor(config: BaseModelConfig, tokenizer: PreTrainedTokenizerFast) -> LlavaProcessor:
    """Image processor + tokenizer in one object, reloadable offline with ``AutoProcessor.from_pretrained``.

    The processor expands each ``<image>`` in the text to one token per patch (or ResNet cell),
    ``(height/stride) * (width/stride)``; LLaVA's processor serves both towers.
    """
    height, width = config.image_shape
    image_processor = SiglipImageProcessor(size={"height": height, "width": width},
                                           image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])
    return LlavaProcessor(image_processor=image_processor, tokenizer=tokenizer, patch_size=config.token_stride,
                          vision_feature_select_strategy="full", num_additional_image_tokens=0, image_token=IMAGE)


def save_base(folder: str | Path, model: PreTrainedModel, processor: LlavaProcessor, action_tok: ActionTokenizer,
              state_tok: ActionTokenizer, metadata: dict, config: BaseModelConfig | None = None) -> Path:
    """Save everything needed to use the model again: weights (safetensors), processor, bins, config.

    ``config`` defaults to the sizes read back from ``model`` (with the default seed and max_text_tokens);
    pass the config that built the model to record those too.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder, safe_serialization=True)
    processor.save_pretrained(folder)
    save_tokenizers(folder, action_tok, state_tok)
    config = config or config_of(model)
    course_file = {"layout_version": LAYOUT_VERSION, "config": config.to_dict(), "metadata": metadata}
    (folder / COURSE_FILE).write_text(json.dumps(course_file, indent=2))
    return folder


def config_of(model: PreTrainedModel) -> BaseModelConfig:
    """The sizes of ``model`` as a :class:`BaseModelConfig` (seed and max_text_tokens cannot be read back)."""
    vision, text = model.config.vision_config, model.config.text_config
    text_sizes = dict(text_hidden=text.hidden_size, text_layers=text.num_hidden_layers,
                      text_heads=text.num_attention_heads, text_intermediate=text.intermediate_size)
    if vision.model_type == "timm_wrapper":
        stride = vision.model_args.get("output_stride", 32)
        side = round(model.config.image_seq_length ** 0.5)
        if side * side != model.config.image_seq_length:  # a non-square grid: its height and width are not in the model
            raise ValueError(f"this model's {model.config.image_seq_length} image tokens are not a square grid, so its "
                             "image size cannot be read back from it: pass the BaseModelConfig that built it")
        return BaseModelConfig(vision_tower="resnet", image_size=stride * side,
                               resnet_channels=tuple(vision.model_args["channels"]), resnet_stride=stride,
                               **text_sizes)
    return BaseModelConfig(vision_tower="vit", image_size=vision.image_size, patch_size=vision.patch_size,
                           vision_hidden=vision.hidden_size, vision_layers=vision.num_hidden_layers,
                           vision_heads=vision.num_attention_heads, **text_sizes)


def looks_like_a_hub_id(folder: str | Path) -> bool:
    """``"openvla/openvla-7b"``: an ``owner/name`` that is not a folder here."""
    text = str(folder)
    return not Path(text).exists() and text.count("/") == 1 and not text.startswith((".", "/", "~"))


def missing_folder_error(folder: str | Path) -> FileNotFoundError:
    """The error for a model folder that is not there: a hub id is told where hub models load, a path how to build it."""
    if looks_like_a_hub_id(folder):
        return FileNotFoundError(
            f"{folder!s} is a Hugging Face Hub id, not a course model folder: the course's loaders read folders on disk. "
            "Load hub models with course_lib.vla.hub.load_openvla (a GPU and the hub; notebook 04b, section 8).")
    return FileNotFoundError(f"model folder {folder} does not exist; {REBUILD_HINT}.")


def _require_files(folder: Path) -> None:
    required = ["config.json", "model.safetensors", "processor_config.json", COURSE_FILE]
    if not folder.is_dir():
        raise missing_folder_error(folder)
    missing = [name for name in required if not (folder / name).exists()]
    if missing:
        raise FileNotFoundError(f"model folder {folder} lacks {missing}; {REBUILD_HINT}.")


def load_model_config(folder: str | Path) -> BaseModelConfig:
    """The :class:`BaseModelConfig` saved in ``course_vla.json``; a layout this version cannot read is refused,
    naming the rebuild command. Layout 1 (before the ResNet tower) is read as the ViT base it is."""
    path = Path(folder) / COURSE_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found; {REBUILD_HINT}.")
    saved = json.loads(path.read_text())
    layout = saved.get("layout_version", 1)
    if layout == 1:  # before the choice of tower, every base had the SigLIP ViT
        return BaseModelConfig.from_dict({**saved["config"], "vision_tower": "vit"})
    if layout != LAYOUT_VERSION:
        raise ValueError(f"{Path(folder)} holds a base of layout {layout}, which this course version cannot read "
                         f"(it reads layouts 1 and {LAYOUT_VERSION}); {REBUILD_HINT}.")
    return BaseModelConfig.from_dict(saved["config"])


def load_metadata(folder: str | Path) -> dict:
    """The metadata dict given to :func:`save_base` (training command, seed, dataset...)."""
    return json.loads((Path(folder) / COURSE_FILE).read_text())["metadata"]


def load_base(folder: str | Path, device: str = "cpu", quantization: int | None = None
              ) -> tuple[PreTrainedModel, LlavaProcessor, ActionTokenizer, ActionTokenizer]:
    """Load ``(model, processor, action_tok, state_tok)`` saved by :func:`save_base`, fully offline.

    ``quantization`` = 8 or 4 loads the language model with bitsandbytes (see :mod:`course_lib.vla.quantize`).
    """
    folder = Path(folder)
    _require_files(folder)
    load_model_config(folder)  # refuses an older layout before transformers builds the wrong model
    if quantization is None:
        model = AutoModelForImageTextToText.from_pretrained(folder).to(device)
    else:
        from course_lib.vla.quantize import load_quantized

        model = load_quantized(folder, quantization, device)
    processor = AutoProcessor.from_pretrained(folder)
    processor.tokenizer.padding_side = "left"
    action_tok, state_tok = load_tokenizers(folder)
    return model.eval(), processor, action_tok, state_tok


def count_parameters(model: torch.nn.Module) -> tuple[int, int]:
    """``(trainable, total)`` parameter counts (a 4-bit weight is counted as its logical size)."""
    trainable = total = 0
    for parameter in model.parameters():
        count = parameter.numel()
        if getattr(parameter, "quant_state", None) is not None or parameter.__class__.__name__ == "Params4bit":
            count *= 2  # bitsandbytes packs two 4-bit values per byte element
        total += count
        trainable += count if parameter.requires_grad else 0
    return trainable, total


def parameter_report(model: torch.nn.Module) -> str:
    """One line in the format of PEFT's ``print_trainable_parameters``."""
    trainable, total = count_parameters(model)
    return f"trainable params: {trainable:,} || all params: {total:,} || trainable%: {100 * trainable / max(total, 1):.2f}"
