"""The real thing: OpenVLA-7B from the Hugging Face Hub, 4-bit, on a CUDA GPU.

NOT RUN BY THE COURSE: the course machines have no hub access and no GPU. The code follows OpenVLA's README
(``AutoModelForVision2Seq`` + ``trust_remote_code=True`` + ``predict_action``) and is guarded so that it
fails *before* a 15 GB download with a message naming the fix.

OpenVLA's remote code targets transformers 4.40.1 (see ``environment-openvla.yml``). Under transformers
>= 4.50 it needs patches, and then ``generate()`` silently ignores the image when the KV cache is on
(openvla/openvla issue #346) -- a model that looks fine and answers blind. Hence the version guard.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

OPENVLA_ID = "openvla/openvla-7b"
MAX_TRANSFORMERS = (4, 50)
GPU_MEMORY_GB = {4: 8, 8: 12, 16: 16}  # approximate GPU memory to run inference, by weight bits (bf16 = 16)
ENV_HINT = ("use the environment of environment-openvla.yml (conda env create -f environment-openvla.yml, then "
            "pip install --no-deps -e .), which runs this module only: the notebooks stay in the course's environment")


def _version_tuple(version: str) -> tuple[int, int]:
    major, minor = version.split(".")[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)


def check_transformers(version: str | None = None) -> None:
    """RuntimeError unless transformers is older than 4.50 (OpenVLA's remote code and issue #346)."""
    if version is None:
        import transformers

        version = transformers.__version__
    if _version_tuple(version) >= MAX_TRANSFORMERS:
        raise RuntimeError(
            f"transformers {version} is installed; OpenVLA's remote code needs < 4.50 (it was made with 4.40.1). "
            "Newer versions break its code, and once patched generate() ignores the image (openvla/openvla#346). "
            f"To run OpenVLA-7B, {ENV_HINT}."
        )


def check_cuda(bits: int, device: str) -> None:
    """RuntimeError when a CUDA GPU is asked for but absent (bitsandbytes 4/8-bit OpenVLA needs one)."""
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(
            f"no CUDA GPU found; OpenVLA-7B at {bits}-bit needs a GPU with about {GPU_MEMORY_GB[bits]} GB of memory "
            "(bf16 about 16 GB). Run this on a GPU machine (e.g. a cloud notebook), or use the course's small base model on CPU."
        )


def check_weights_reachable(model_id: str) -> None:
    """RuntimeError when ``model_id`` is neither a local folder nor downloadable (offline mode)."""
    if Path(model_id).is_dir():
        return
    if os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False"):
        raise RuntimeError(
            f"HF_HUB_OFFLINE is set and {model_id!r} is not a local folder. The OpenVLA-7B weights (~15 GB) need the "
            "Hugging Face Hub or a local copy: unset HF_HUB_OFFLINE on a machine with internet, or pass model_id=<folder "
            "holding a downloaded copy (huggingface-cli download openvla/openvla-7b --local-dir ...)>."
        )


def load_openvla(model_id: str = OPENVLA_ID, bits: int | None = 4, device: str = "cuda"):
    """``(model, processor)`` for OpenVLA-7B, quantized with bitsandbytes (``bits`` = 4 NF4, 8, or None = bf16)."""
    check_transformers()
    check_cuda(bits or 16, device)
    check_weights_reachable(model_id)
    import torch
    from transformers import AutoModelForVision2Seq, AutoProcessor, BitsAndBytesConfig

    quantization = None
    if bits == 4:
        quantization = BitsAndBytesConfig(load_in_4bit=True, bnb_4bit_quant_type="nf4", bnb_4bit_compute_dtype=torch.bfloat16)
    elif bits == 8:
        quantization = BitsAndBytesConfig(load_in_8bit=True)
    processor = AutoProcessor.from_pretrained(model_id, trust_remote_code=True)
    model = AutoModelForVision2Seq.from_pretrained(
        model_id, torch_dtype=torch.bfloat16, quantization_config=quantization, low_cpu_mem_usage=True,
        trust_remote_code=True, device_map=device if quantization is not None else None,
    )
    if quantization is None:
        model = model.to(device)
    return model.eval(), processor


def check_unnorm_key(model, unnorm_key: str) -> None:
    """ValueError listing the dataset keys OpenVLA has statistics for, when ``unnorm_key`` is not one."""
    keys = sorted(getattr(model, "norm_stats", {}) or {})
    if unnorm_key not in keys:
        raise ValueError(
            f"unnorm_key {unnorm_key!r} is not in model.norm_stats. OpenVLA un-normalizes actions with the statistics "
            f"of one training dataset; choose the closest robot/setup among: {keys}."
        )


def predict_action_openvla(model, processor, image: np.ndarray, instruction: str, unnorm_key: str) -> np.ndarray:
    """One 7-D end-effector action (dx, dy, dz, droll, dpitch, dyaw, gripper), as OpenVLA's README does it.

    Note that OpenVLA predicts end-effector deltas for its training robots, not SO-100 joint angles: using it
    on the SO-100 needs fine-tuning on SO-100 data (the course's LoRA recipe) and new statistics.
    """
    check_unnorm_key(model, unnorm_key)
    import torch
    from PIL import Image

    prompt = f"In: What action should the robot take to {instruction}?\nOut:"
    inputs = processor(prompt, Image.fromarray(np.asarray(image, dtype=np.uint8))).to(model.device, dtype=torch.bfloat16)
    return np.asarray(model.predict_action(**inputs, unnorm_key=unnorm_key, do_sample=False))
