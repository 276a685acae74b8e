"""What a VLA run builds, saves and resumes from: one model per regime, ``best/`` and ``last/`` folders.

``pretrain`` and ``scratch`` build a fresh base (tokenizers from the training frames' statistics);
``full`` and ``lora`` load a pretrained one (``lora`` adds adapters). A run folder holds
``train_config.json`` (what was asked), ``progress.json`` (the curves), ``best/`` (the lowest
validation loss) and ``last/`` (the latest evaluation, with the optimizer state to resume from).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from course_lib.vla.action_tokenizer import ActionTokenizer, save_tokenizers
from course_lib.vla.base import BaseModelConfig

from course_lib.vla.train_config import FRESH_REGIMES, saved_with_defaults  # noqa: F401  (names kept here)

if TYPE_CHECKING:
    from course_lib.vla.data import VLAFrames
    from course_lib.vla.train_config import VLATrainConfig
CONFIG_FILE = "train_config.json"
PROGRESS_FILE = "progress.json"
RUN_FILE = "vla_run.json"
"""Written into ``best/`` and ``last/``: what :class:`course_lib.vla.policy.VLAPolicy` needs to load them."""
TRAINING_STATE_FILE = "training_state.pt"
RESUME_MAY_CHANGE = ("output_dir", "threads", "max_minutes", "cache_dir")
"""Fields that do not change what is learned, so a resumed run may set them differently."""
RUN_IDENTITY = ("output_dir", "regime", "dataset_roots", "base_dir", "init_dir")
"""The fields :func:`default_settings` keeps from the run: those without a default, and the base (lora needs one)."""


def resolve_run_folder(folder: Path) -> Path:
    """A run folder means its ``best/``; a ``best/``, ``last/`` or base folder means itself."""
    folder = Path(folder)
    return folder / "best" if (folder / "best").is_dir() else folder


def fresh_model(config: VLATrainConfig, frames: VLAFrames, train_idx: np.ndarray):
    """A new base: model and processor (random, or a VLM stage's), and tokenizers from the frames' statistics."""
    from course_lib.vla.base import build_base_model, build_processor, instruction_corpus, train_text_tokenizer
    from course_lib.vla.data import dataset_stats

    if config.init_dir is not None:
        from course_lib.vla.vlm import load_vlm

        model, processor = load_vlm(resolve_run_folder(config.init_dir))
    else:
        tokenizer = train_text_tokenizer(instruction_corpus())
        processor = build_processor(config.model, tokenizer)
        model = build_base_model(config.model, tokenizer)
    vocab_size = model.config.text_config.vocab_size
    stats = dataset_stats(frames, train_idx)
    action_tok = ActionTokenizer.from_stats(stats["action"], vocab_size)
    state_tok = ActionTokenizer.from_stats(stats["state"], vocab_size)
    return model, processor, action_tok, state_tok


def load_pretrained(config: VLATrainConfig):
    """The base of ``full`` and ``lora``, with LoRA adapters added for ``lora``."""
    from course_lib.vla.base import load_base
    from course_lib.vla.lora import add_lora

    model, processor, action_tok, state_tok = load_base(resolve_run_folder(config.base_dir))
    if config.regime == "lora":
        model = add_lora(model, config.lora)
    return model, processor, action_tok, state_tok


def resumed_model(config: VLATrainConfig, last: Path):
    """The model saved in ``last/``: the whole model, or the base with the saved (trainable) adapter."""
    from course_lib.vla.base import load_base
    from course_lib.vla.lora import load_adapter

    if config.regime != "lora":
        return load_base(last)
    model, processor, action_tok, state_tok = load_base(resolve_run_folder(config.base_dir))
    return load_adapter(model, last, trainable=True), processor, action_tok, state_tok


def save_model(folder: Path, config: VLATrainConfig, model_config: BaseModelConfig, model, processor, action_tok,
               state_tok, step: int, training_state: dict | None = None, head=None) -> None:
    """Write a loadable model into ``folder`` (replacing it only once the new one is complete).

    ``pretrain``/``scratch``/``full`` save the whole model (a base others can fine-tune); ``lora``
    saves only the adapter, the tokenizers and the path of the base it belongs to.
    ``training_state`` (optimizer, step) goes in the same folder, so a resume never finds one without the other.
    An OFT ``head`` is saved beside the weights (``oft_head.safetensors``).
    """
    import torch

    from course_lib.vla.base import save_base
    from course_lib.vla.lora import save_adapter

    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    run_info = {"regime": config.regime, "step": step, "chunk_size": config.chunk_size, "head": config.head,
                "look_first": config.look_first,
                "shows_state": config.state_dropout < 1,
                "max_text_tokens": model_config.max_text_tokens, "image_size": model_config.image_size,
                "camera": config.camera, **base_location(config.base_dir, folder)}
    if config.regime == "lora":
        save_adapter(model, partial)
        save_tokenizers(partial, action_tok, state_tok)
    else:
        save_base(partial, model, processor, action_tok, state_tok, metadata=run_info, config=model_config)
    if head is not None:
        from course_lib.vla.oft import save_head

        save_head(partial, head)
    (partial / RUN_FILE).write_text(json.dumps(run_info, indent=2))
    if training_state is not None:
        torch.save(training_state, partial / TRAINING_STATE_FILE)
    shutil.rmtree(folder, ignore_errors=True)
    partial.rename(folder)


def base_location(base_dir: Path | None, folder: Path) -> dict:
    """Where the base of a run saved in ``folder`` lies: its absolute path, and the path from ``folder``.

    The relative path keeps a run working after the checkout (or the workspace with its bases) moves: a LoRA
    run holds only the adapter, and without its base it is nothing.
    """
    if base_dir is None:
        return {"base_dir": None}
    base = resolve_run_folder(base_dir).resolve()
    return {"base_dir": str(base), "base_dir_from_run": os.path.relpath(base, Path(folder).resolve())}


def recorded_base(folder: Path, info: dict) -> Path | None:
    """The base a run saved in ``folder`` was trained on: where it was, else where it is relative to the run."""
    candidates = [info.get("base_dir"), info.get("base_dir_from_run") and Path(folder) / info["base_dir_from_run"]]
    return next((Path(c) for c in candidates if c and Path(c).is_dir()), None)


def default_settings(config: VLATrainConfig) -> dict:
    """``config`` with every optional setting at its default, as ``to_json`` writes it.

    A run saved by an older course version lacks the settings added since; they take these values,
    so the run still resumes as long as it would have learned the same thing.
    """
    return type(config)(**{name: getattr(config, name) for name in RUN_IDENTITY}).to_json()


def check_resumable(config: VLATrainConfig) -> None:
    """Refuse to continue a run made with other settings: its checkpoint would mean something else."""
    saved_path = config.output_dir / CONFIG_FILE
    if not saved_path.is_file():
        return
    saved = saved_with_defaults(saved_path, default_settings(config))
    current = config.to_json()
    differ = sorted(name for name in set(saved) | set(current)
                    if name not in RESUME_MAY_CHANGE and saved.get(name) != current.get(name))
    if differ:
        raise ValueError(
            f"{config.output_dir} holds a run with other settings ({', '.join(differ)} differ: "
            f"{ {name: saved.get(name) for name in differ} } there). Pick a new --output-dir, or delete "
            "that folder to start over.")
