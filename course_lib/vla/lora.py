"""LoRA on the language model: train a few small matrices, keep the base model's weights frozen.

Each targeted ``Linear`` W gets a parallel low-rank update ``(alpha / r) * B @ A`` with ``A: r x in`` and
``B: out x r`` (B starts at zero, so training starts exactly at the base model). Only A and B are trained.

Targets, as regexes on module names:

* ``"attention"``: the language model's ``q_proj/k_proj/v_proj/o_proj``. The bare names would ALSO hit
  SigLIP's ``q_proj/k_proj/v_proj`` in the vision tower, hence the ``language_model`` in the pattern.
* ``"all-linear"``: every linear layer of the language model (attention and the MLP's
  ``gate_proj/up_proj/down_proj``). It excludes the vision tower, the projector and ``lm_head`` -- PEFT's
  own ``"all-linear"`` also leaves out the output layer, and it would adapt the vision tower.

An adapter only makes sense on the base it was trained on, so :func:`save_adapter` writes a fingerprint of
the base beside it and :func:`load_adapter` refuses another base.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import torch
from peft import LoraConfig, PeftModel, get_peft_model

from course_lib.vla.base import parameter_report

TARGETS = {
    "attention": r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj)",
    "all-linear": r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)",
}
FINGERPRINT_FILE = "base_fingerprint.json"
CHECKSUM_RTOL = 1e-3  # tolerate a base loaded in another dtype (bf16) or device, not another base


@dataclass
class LoraSettings:
    """LoRA hyper-parameters. OpenVLA's own fine-tuning script uses r=32 on all linear layers."""

    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    targets: str = "attention"

    def lora_config(self) -> LoraConfig:
        if self.targets not in TARGETS:
            raise ValueError(f"targets={self.targets!r} is unknown; choose one of {sorted(TARGETS)}.")
        return LoraConfig(r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout,
                          target_modules=TARGETS[self.targets], bias="none")


def add_lora(model: torch.nn.Module, settings: LoraSettings) -> PeftModel:
    """Wrap ``model`` with fresh LoRA adapters; every base weight is frozen (only adapters train)."""
    fingerprint = base_fingerprint(model)
    peft_model = get_peft_model(model, settings.lora_config())
    peft_model.course_base_fingerprint = fingerprint
    return peft_model


def lora_report(peft_model: PeftModel) -> str:
    """Trainable counts (as PEFT's ``print_trainable_parameters``) and which module kinds got adapters."""
    adapted = Counter(name.rsplit(".", 1)[-1] for name, module in peft_model.named_modules() if hasattr(module, "lora_A") and module.lora_A)
    in_vision = sum(1 for name, module in peft_model.named_modules() if hasattr(module, "lora_A") and module.lora_A and "vision_tower" in name)
    kinds = ", ".join(f"{kind} x{count}" for kind, count in sorted(adapted.items()))
    return f"{parameter_report(peft_model)}\nadapters on: {kinds} (vision tower: {in_vision})"


def base_fingerprint(model: torch.nn.Module) -> dict:
    """Identify a base: sha256 of its architecture sizes plus the sum of every weight tensor (dtype-tolerant).

    Every tensor, not a few: two bases can share embeddings and differ in one transformer layer. Weights an 8- or
    4-bit load has turned into integers are left out (their sums mean nothing); the norms, embeddings, vision tower
    and output layer around them stay in full precision, so another base still shows.
    """
    model = _unwrapped(model)
    sizes = _architecture(model)
    checksums = {_base_name(name): float(weight.detach().double().sum()) for name, weight in model.named_parameters()
                 if weight.is_floating_point() and "lora_" not in name}
    return {
        "name": str(getattr(model.config, "_name_or_path", "") or "built in memory"),
        "architecture": sizes,
        "config_sha256": hashlib.sha256(json.dumps(sizes, sort_keys=True).encode()).hexdigest(),
        "weight_checksums": checksums,
    }


def _base_name(name: str) -> str:
    """A weight's name without PEFT's ``base_layer`` wrapper, so a base reads the same with or without adapters."""
    return name.replace(".base_layer.", ".")


def _unwrapped(model: torch.nn.Module) -> torch.nn.Module:
    return model.get_base_model() if isinstance(model, PeftModel) else model


def _architecture(model: torch.nn.Module) -> dict:
    text, vision = model.config.text_config, model.config.vision_config
    keys = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads")
    return {
        "text": {key: getattr(text, key, None) for key in keys},
        "vision": {key: getattr(vision, key, None) for key in keys[1:] + ("image_size", "patch_size", "model_args")},
    }


def _mismatch(saved: dict, given: dict) -> str | None:
    """Why ``given`` is not the base ``saved`` describes, or None when it is."""
    if saved["config_sha256"] != given["config_sha256"]:
        return f"architecture {saved['architecture']} vs {given['architecture']}"
    for name, value in saved["weight_checksums"].items():
        other = given["weight_checksums"].get(name)
        if other is not None and abs(other - value) > CHECKSUM_RTOL * max(abs(value), 1.0):
            return f"same architecture but different weights ({name} sums to {other} instead of {value})"
    return None


def save_adapter(peft_model: PeftModel, folder: str | Path) -> Path:
    """Save only the adapter weights (safetensors, a few hundred kB) and the fingerprint of their base."""
    folder = Path(folder)
    peft_model.save_pretrained(folder, safe_serialization=True)
    fingerprint = getattr(peft_model, "course_base_fingerprint", None) or base_fingerprint(peft_model)
    (folder / FINGERPRINT_FILE).write_text(json.dumps(fingerprint, indent=2))
    return folder


def load_adapter(base_model: torch.nn.Module, folder: str | Path, trainable: bool = False) -> PeftModel:
    """Attach a saved adapter to ``base_model``; ValueError if it was trained on a different base."""
    folder = Path(folder)
    fingerprint_path = folder / FINGERPRINT_FILE
    if not (folder / "adapter_config.json").exists():
        raise FileNotFoundError(f"no adapter in {folder} (adapter_config.json missing); train one and save it with course_lib.vla.lora.save_adapter.")
    given = base_fingerprint(base_model)
    if fingerprint_path.exists():
        saved = json.loads(fingerprint_path.read_text())
        reason = _mismatch(saved, given)
        if reason is not None:
            raise ValueError(
                f"the adapter in {folder} was trained on base {saved['name']!r} but the given base is "
                f"{given['name']!r}: {reason}. Load the base "
                "the adapter was trained on (course_lib.vla.base.load_base on that folder), or retrain the adapter on this base."
            )
    peft_model = PeftModel.from_pretrained(base_model, folder, is_trainable=trainable)
    peft_model.course_base_fingerprint = given
    return peft_model


def merge_lora(peft_model: PeftModel) -> torch.nn.Module:
    """Fold ``B @ A`` into the base weights: one plain model, same outputs, no adapter overhead at inference."""
    return peft_model.merge_and_unload()
