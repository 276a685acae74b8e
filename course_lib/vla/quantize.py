"""Load the language model in 8-bit or 4-bit with bitsandbytes, to fit a big VLA in a small GPU.

* 8-bit (LLM.int8): what the fine-tuning tutorial suggests. Weights take 1 byte instead of 2 (bf16).
* 4-bit NF4: what OpenVLA's own LoRA script (``vla-scripts/finetune.py``) uses -- QLoRA: frozen 4-bit base,
  LoRA adapters trained in higher precision on top.

Approximate GPU memory for the *weights* of OpenVLA-7B (~7.5 B parameters, arithmetic, not measured here):
bf16 ~15 GB, 8-bit ~8 GB, 4-bit ~5 GB (the vision towers stay in bf16). Running it adds activations and the
KV cache (a few GB); LoRA fine-tuning adds gradients, optimizer state for the adapters and activations for
the batch -- plan for a 24 GB card with 4-bit and a small batch, more for 8-bit or bf16.

Only the language model's linear layers are quantized: the vision tower, the projector and ``lm_head`` stay
in full precision (``llm_int8_skip_modules``, with transformers 5's module paths ``model.vision_tower``,
``model.multi_modal_projector``). bitsandbytes 0.50 runs both modes on CPU, which is how the course shows
the memory saving without a GPU; on CPU it is *slower*, not faster.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch
from transformers import AutoModelForImageTextToText, BitsAndBytesConfig, PreTrainedModel

SKIP_MODULES = ["model.vision_tower", "model.multi_modal_projector", "lm_head"]
BLOCK_SIZE = 64  # bitsandbytes' 4-bit CPU kernel quantizes the inputs of a layer in blocks of 64


def quantization_config(bits: int) -> BitsAndBytesConfig:
    """bitsandbytes settings for ``bits`` = 8 (LLM.int8) or 4 (NF4, float32 compute so it runs on CPU)."""
    if bits == 8:
        return BitsAndBytesConfig(load_in_8bit=True, llm_int8_skip_modules=SKIP_MODULES)
    if bits == 4:
        return BitsAndBytesConfig(load_in_4bit=True, bnb_4bit_quant_type="nf4", bnb_4bit_compute_dtype=torch.float32,
                                  llm_int8_skip_modules=SKIP_MODULES)
    raise ValueError(f"bits={bits} is not supported; use 8 (LLM.int8) or 4 (NF4), or None for full precision.")


def load_quantized(folder: str | Path, bits: int, device: str = "cpu") -> PreTrainedModel:
    """The model saved in ``folder`` (by ``save_base``) with its language model quantized to ``bits``."""
    if bits not in (8, 4):
        raise ValueError(f"load_quantized loads in 8 or 4 bits, got bits={bits!r}; for full precision use "
                         "course_lib.vla.base.load_base(folder) instead.")
    if bits == 4:
        _check_4bit_widths(Path(folder))
    # 8-bit matmuls log "inputs will be cast from float32 to float16" on every call: true, expected, noisy
    logging.getLogger("bitsandbytes.autograd._functions").setLevel(logging.ERROR)
    model = AutoModelForImageTextToText.from_pretrained(folder, quantization_config=quantization_config(bits), device_map=device)
    return model.eval()


def _check_4bit_widths(folder: Path) -> None:
    text = json.loads((folder / "config.json").read_text())["text_config"]
    widths = {"hidden_size": text["hidden_size"], "intermediate_size": text["intermediate_size"]}
    bad = {name: width for name, width in widths.items() if width % BLOCK_SIZE}
    if bad:
        raise ValueError(f"4-bit on CPU needs language-model widths that are multiples of {BLOCK_SIZE}, but {bad}; "
                         "use 8-bit, or build the base with text_hidden/text_intermediate multiples of 64.")


def footprint_mb(model: PreTrainedModel) -> float:
    """Memory taken by the weights and buffers, in MiB (transformers' ``get_memory_footprint``)."""
    return model.get_memory_footprint() / 2**20


def memory_table(folder: str | Path) -> dict[str, float]:
    """Footprint in MiB of the saved model at full precision and in 8- and 4-bit: ``fp32``, ``bnb8``, ``bnb4``."""
    table = {"fp32": footprint_mb(AutoModelForImageTextToText.from_pretrained(folder))}
    for bits in (8, 4):
        table[f"bnb{bits}"] = footprint_mb(load_quantized(folder, bits))
    return table
