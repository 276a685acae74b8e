"""A tiny SmolVLM, as a folder that LeRobot's unmodified SmolVLA code builds its backbone from.

SmolVLA = a SmolVLM vision-language model (``HuggingFaceTB/SmolVLM2-500M-Video-Instruct`` in
``lerobot/smolvla_base``) + a small "action expert" transformer that attends to the VLM's features and
predicts a chunk of actions by flow matching. LeRobot reads three things from the name in
``SmolVLAConfig.vlm_model_name``: the model config (``AutoConfig``), the processor (``AutoProcessor``) and
the tokenizer (``AutoTokenizer``, in the policy's pre-processor). A *local folder* with those files works
just as a hub id does, and ``load_vlm_weights=False`` makes LeRobot build the VLM with random weights
from the config, so nothing is downloaded.

The course ships such a folder in ``data/smolvlm_tiny`` (a few kB: no weights, only config and
tokenizer) and can rebuild it with :func:`build_backbone`. The same shape as SmolVLM at toy size: a
SigLIP-style vision encoder, a pixel-shuffle connector and a Llama-style language model. With the hub,
``--policy.path=lerobot/smolvla_base`` replaces all of this.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from course_lib.config import DATA_DIR

SHIPPED_BACKBONE = DATA_DIR / "smolvlm_tiny"
BACKBONE_PLACEHOLDER = "<course data>/smolvlm_tiny"
"""What the shipped SmolVLA base names its backbone by: a checkout's absolute path would not survive a move."""
HUB_BASE = "lerobot/smolvla_base"
"""LeRobot's pretrained SmolVLA (450 M parameters), for learners with the hub and a GPU."""
REQUIRED_FILES = ("config.json", "tokenizer.json", "tokenizer_config.json", "processor_config.json")
COURSE_FILE = "course_backbone.json"
REBUILD_HINT = "rebuild it with `python -m course_lib.smolvla.backbone` (or build_backbone(folder) in Python)"

# SmolVLM's own special tokens: SmolVLA looks up the first two by these attribute names, and SmolVLM's
# processor the others; BOS/EOS/PAD are what any tokenizer needs.
SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
PAD, BOS = "<|pad|>", "<|im_start|>"


@dataclass(frozen=True)
class BackboneConfig:
    """The tiny VLM's sizes. The image is square: LeRobot pads the camera frame to ``image_size``."""

    image_size: int = 128
    patch_size: int = 16
    """128 / 16 = 8×8 patches; the connector's pixel shuffle (``scale_factor`` 2) makes 16 image tokens."""
    scale_factor: int = 2
    vision_hidden: int = 64
    vision_layers: int = 2
    text_hidden: int = 64
    text_layers: int = 4
    heads: int = 4
    kv_heads: int = 2
    text_vocab: int = 256
    """Byte-level BPE tokens trained on the course's instructions (the real SmolVLM has 49,280)."""

    @property
    def image_tokens(self) -> int:
        return (self.image_size // self.patch_size // self.scale_factor) ** 2


def train_tokenizer(vocab_size: int):
    """A byte-level BPE with SmolVLM's special tokens, trained on the course's instructions.

    Byte level: no word is ever unknown; a new one splits into smaller pieces, down to single characters.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from course_lib.vla.base import instruction_corpus

    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=[PAD, BOS, *SPECIAL_TOKENS.values()],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tokenizer.train_from_iterator(instruction_corpus(), trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token=PAD, bos_token=BOS,
                                   eos_token=SPECIAL_TOKENS["end_of_utterance_token"],
                                   extra_special_tokens=SPECIAL_TOKENS)


def smolvlm_config(config: BackboneConfig, tokenizer):
    """transformers' ``SmolVLMConfig`` at the sizes of ``config``, for ``tokenizer``'s vocabulary."""
    from transformers import SmolVLMConfig

    head_dim = config.text_hidden // config.heads
    return SmolVLMConfig(
        vision_config=dict(hidden_size=config.vision_hidden, intermediate_size=2 * config.vision_hidden,
                           num_hidden_layers=config.vision_layers, num_attention_heads=config.heads,
                           image_size=config.image_size, patch_size=config.patch_size),
        text_config=dict(model_type="llama", hidden_size=config.text_hidden, intermediate_size=2 * config.text_hidden,
                         num_hidden_layers=config.text_layers, num_attention_heads=config.heads,
                         num_key_value_heads=config.kv_heads, head_dim=head_dim, vocab_size=len(tokenizer),
                         max_position_embeddings=512, pad_token_id=tokenizer.pad_token_id),
        scale_factor=config.scale_factor, image_token_id=tokenizer.convert_tokens_to_ids(SPECIAL_TOKENS["image_token"]),
        pad_token_id=tokenizer.pad_token_id, tie_word_embeddings=False,
    )


def build_backbone(folder: str | Path = SHIPPED_BACKBONE, config: BackboneConfig = BackboneConfig()) -> Path:
    """Write the config, tokenizer and processor of a tiny SmolVLM into ``folder``; deterministic."""
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer = train_tokenizer(config.text_vocab)
    smolvlm_config(config, tokenizer).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    # LeRobot resizes and pads the frames itself; the processor is loaded for its tokenizer only.
    image_processor = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False,
                                            max_image_size={"longest_edge": config.image_size})
    SmolVLMProcessor(image_processor=image_processor, tokenizer=tokenizer, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=config.image_tokens).save_pretrained(folder)
    (folder / COURSE_FILE).write_text(json.dumps(asdict(config), indent=2) + "\n")
    return folder


def check_backbone(folder: str | Path) -> Path:
    """``folder`` as a path, or a clear error when it is not a complete backbone folder.

    Without this check, LeRobot would treat the missing folder as a hub id and fail offline with a
    message about the hub, not about the folder.
    """
    folder = Path(folder)
    missing = [name for name in REQUIRED_FILES if not (folder / name).is_file()]
    if missing:
        what = "does not exist" if not folder.is_dir() else f"lacks {', '.join(missing)}"
        raise FileNotFoundError(f"The SmolVLM backbone folder {folder} {what}: {REBUILD_HINT}. "
                                f"With the model hub, use --policy.path={HUB_BASE} instead.")
    return folder


def resolve_backbone(name: str) -> str:
    """The backbone a saved SmolVLA names, as a folder of this checkout when the name is the shipped one.

    A checkpoint records the backbone's absolute path at training time (the shipped base, a placeholder).
    After the checkout moves that path is gone, and LeRobot would take it for a hub id (``HFValidationError``).
    """
    if name == BACKBONE_PLACEHOLDER or (Path(name).name == SHIPPED_BACKBONE.name and not Path(name).is_dir()):
        return str(SHIPPED_BACKBONE)
    return name


def resolve_backbone_paths(policy_config) -> dict:
    """Point a loaded SmolVLA config at this checkout's backbone, in place; return the pre-processor
    overrides (``make_pre_post_processors(preprocessor_overrides=...)``) that do the same for its tokenizer."""
    if policy_config.type != "smolvla":
        return {}
    policy_config.vlm_model_name = resolve_backbone(policy_config.vlm_model_name)
    return {"tokenizer_processor": {"tokenizer_name": policy_config.vlm_model_name}}


def full_precision_on_cpu(policy):
    """A SmolVLA whose VLM was loaded pretrained (``load_vlm_weights=True``), cast to float32 when it runs on a CPU.

    LeRobot loads a pretrained SmolVLM in bfloat16, and the action expert follows its dtype: right for a GPU.
    On a CPU the course casts the whole policy to float32 instead: bfloat16 keeps 8 bits of mantissa, so an
    AdamW update smaller than about 1/256 of a weight is rounded away, and most CPUs have no bfloat16 units.
    Any other policy is returned as it is.
    """
    import torch

    config = getattr(policy, "config", None)
    if getattr(config, "type", None) == "smolvla" and str(config.device).startswith("cpu"):
        policy.to(torch.float32)
    return policy


def every_weight_from_the_checkpoint(policy_config) -> None:
    """Make a SmolVLA loaded from a checkpoint build its VLM from the config, in float32, in place.

    A checkpoint holds every weight, the VLM's too. With ``load_vlm_weights=True`` LeRobot would first load the
    backbone's weights in bfloat16 and then copy the checkpoint's into them, rounding each to 8 bits of mantissa on
    the way in; building the VLM from its config instead (``False``) keeps the checkpoint's weights exactly.
    """
    if policy_config.type == "smolvla" and str(policy_config.device).startswith("cpu"):
        policy_config.load_vlm_weights = False


def load_backbone_config(folder: str | Path = SHIPPED_BACKBONE) -> BackboneConfig:
    """The sizes a backbone folder was built with (its ``course_backbone.json``)."""
    return BackboneConfig(**json.loads((check_backbone(folder) / COURSE_FILE).read_text()))


if __name__ == "__main__":
    print(f"backbone written to {build_backbone()}")
