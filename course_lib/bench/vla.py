"""Benchmark the OpenVLA-recipe model: LoRA step time, action decoding speed, memory per precision.

``python -m course_lib.bench vla [--base DIR] [--chunk-size 10] [--batch-size 16] [--steps 20] [--threads 1]``
prints ``name=value`` lines: ``trainable_params``, ``total_params`` (LoRA on the language model's
attention), ``lora_step_ms`` (median of a LoRA training step: batch building, forward, backward,
optimizer), ``generate_hz_peft`` and ``generate_hz_merged`` (action chunks decoded per second at
batch 1, with the adapter applied on the fly and merged into the weights), ``actions_per_s_merged``,
``token_actions_per_s`` and ``oft_actions_per_s`` (actions per second at batch 1 on the same merged base:
token by token, and in one pass through an OpenVLA-OFT head, :mod:`course_lib.vla.oft`),
and ``fp32_footprint_mb``, ``bnb8_footprint_mb``, ``bnb4_footprint_mb``.

Then LeRobot's SmolVLA at the course's workshop size (``course_lib.config.TINY_SMOLVLA``, random weights):
``smolvla_step_ms`` (a full training step), ``smolvla_lora_step_ms`` (LoRA with LeRobot's default targets,
r = 16), ``smolvla_trainable_params``/``smolvla_lora_trainable_params``/``smolvla_total_params``, and
``smolvla_actions_per_s`` (actions predicted per second at batch 1: ``chunk_size`` × chunks per second,
each chunk ``num_steps`` flow-matching steps), as ``actions_per_s_merged`` counts the OpenVLA recipe's.

By default it measures the shipped base (``data/vla_base``); without one, a freshly built base of the
default size (random weights: the timings and sizes do not depend on what the weights learned).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from course_lib.config import DATA_DIR

SHIPPED_BASE = DATA_DIR / "vla_base"


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m course_lib.bench vla")
    parser.add_argument("--base", type=Path, help=f"a saved base folder (default: {SHIPPED_BASE} if present)")
    parser.add_argument("--chunk-size", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args(argv)


def _base_folder(args: argparse.Namespace, scratch: Path) -> Path:
    from course_lib.vla.action_tokenizer import ActionTokenizer
    from course_lib.vla.base import (BaseModelConfig, build_base_model, build_processor, instruction_corpus,
                                     save_base, train_text_tokenizer)

    if args.base:
        return args.base
    if (SHIPPED_BASE / "config.json").is_file():
        return SHIPPED_BASE
    config = BaseModelConfig()
    tokenizer = train_text_tokenizer(instruction_corpus())
    stats = {"q01": [-90.0] * 5 + [0.0], "q99": [90.0] * 5 + [100.0]}
    tok = ActionTokenizer.from_stats(stats, len(tokenizer))
    save_base(scratch, build_base_model(config, tokenizer), build_processor(config, tokenizer), tok, tok,
              {"note": "random weights, built by the benchmark"}, config=config)
    return scratch


def _inputs(action_tok, image_shape: tuple[int, int], batch: int, chunk: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    low, high = action_tok.low, action_tok.high
    images = rng.integers(0, 256, (batch, *image_shape, 3), dtype=np.uint8)
    states = rng.uniform(low, high, (batch, len(low)))
    actions = rng.uniform(low, high, (batch, chunk, len(low)))
    return images, ["pick the green cube and place it in the bin"] * batch, states, actions


def lora_step_ms(model, processor, state_tok, action_tok, image_size: tuple[int, int], args) -> float:
    import torch

    from course_lib.vla.prompt import build_batch

    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    model.train()
    times = []
    for step in range(args.steps + 3):
        images, tasks, states, actions = _inputs(action_tok, image_size, args.batch_size, args.chunk_size, step)
        start = time.perf_counter()
        batch = build_batch(processor, state_tok, action_tok, images, tasks, states, actions)
        loss = model(**batch).loss
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times[3:])  # the first steps warm up allocators and caches


def generate_hz(model, processor, state_tok, action_tok, image_size: tuple[int, int], args, head=None) -> float:
    """Chunks per second at batch 1: token decoding, or one pass through ``head`` (OFT) when given."""
    from functools import partial

    from course_lib.vla.inference import generate_actions, generate_oft_actions

    generate = partial(generate_actions, model) if head is None else partial(generate_oft_actions, model, head)
    images, tasks, states, _ = _inputs(action_tok, image_size, 1, args.chunk_size)
    generate(processor, state_tok, action_tok, images, tasks, states, args.chunk_size)
    start = time.perf_counter()
    for _ in range(args.generations):
        generate(processor, state_tok, action_tok, images, tasks, states, args.chunk_size)
    return args.generations / (time.perf_counter() - start)


def smolvla_policy(peft: bool):
    """A workshop-size SmolVLA for a 6-joint arm with one 96×128 camera, and its pre-processor."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.smolvla import SmolVLAConfig, SmolVLAPolicy

    from course_lib.config import SIZES

    options = dict(SIZES["workshop"].train["smolvla"].policy_options)
    config = SmolVLAConfig(device="cpu", push_to_hub=False, **options, input_features={
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 96, 128))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))})
    stats = {key: {"mean": torch.zeros(6), "std": torch.full((6,), 30.0)} for key in ("observation.state", "action")}
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=stats)
    policy = SmolVLAPolicy(config)
    if peft:
        from lerobot.configs.default import PeftConfig

        from course_lib.train import wrap_with_peft

        config.pretrained_path = "random-weights"  # wrap_with_peft names the base it adapts
        policy = wrap_with_peft(policy, PeftConfig(r=16, lora_alpha=16))
    return policy, preprocessor, config


def smolvla_batch(preprocessor, config, batch_size: int, seed: int) -> dict:
    import torch

    generator = torch.Generator().manual_seed(seed)
    return preprocessor({
        "observation.state": torch.randn(batch_size, 6, generator=generator) * 30,
        "observation.images.front": torch.rand(batch_size, 3, 96, 128, generator=generator),
        "action": torch.randn(batch_size, config.chunk_size, 6, generator=generator) * 30,
        "action_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool),
        "task": ["pick the green cube and place it in the bin"] * batch_size,
    })


def smolvla_step_ms(policy, preprocessor, config, args) -> float:
    import torch

    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    policy.train()
    times = []
    for step in range(args.steps + 3):
        start = time.perf_counter()
        loss, _ = policy.forward(smolvla_batch(preprocessor, config, args.batch_size, step))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times[3:])


def smolvla_actions_per_s(policy, preprocessor, config, args) -> float:
    import torch

    policy.eval()
    batch = smolvla_batch(preprocessor, config, 1, 0)
    with torch.inference_mode():
        policy.predict_action_chunk(batch)
        start = time.perf_counter()
        for _ in range(args.generations):
            policy.predict_action_chunk(batch)
    return args.generations * config.chunk_size / (time.perf_counter() - start)


def smolvla_report(args) -> None:
    from course_lib.vla.base import count_parameters

    policy, preprocessor, config = smolvla_policy(peft=False)
    trainable, total = count_parameters(policy)
    print(f"smolvla_total_params={total}")
    print(f"smolvla_trainable_params={trainable}")
    print(f"smolvla_step_ms={smolvla_step_ms(policy, preprocessor, config, args):.1f}")
    print(f"smolvla_actions_per_s={smolvla_actions_per_s(policy, preprocessor, config, args):.1f}")
    lora, preprocessor, config = smolvla_policy(peft=True)
    print(f"smolvla_lora_trainable_params={count_parameters(lora)[0]}")
    print(f"smolvla_lora_step_ms={smolvla_step_ms(lora, preprocessor, config, args):.1f}")


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv or [])
    import torch

    from course_lib.vla.base import count_parameters, load_base, load_model_config
    from course_lib.vla.lora import LoraSettings, add_lora, merge_lora
    from course_lib.vla.quantize import memory_table

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as scratch:
        folder = _base_folder(args, Path(scratch))
        image_size = load_model_config(folder).image_shape
        model, processor, action_tok, state_tok = load_base(folder)
        peft_model = add_lora(model, LoraSettings())
        trainable, total = count_parameters(peft_model)
        print(f"base={folder}")
        print(f"trainable_params={trainable}")
        print(f"total_params={total}")
        print(f"lora_step_ms={lora_step_ms(peft_model, processor, state_tok, action_tok, image_size, args):.1f}")
        peft_hz = generate_hz(peft_model, processor, state_tok, action_tok, image_size, args)
        print(f"generate_hz_peft={peft_hz:.2f}")
        merged = merge_lora(peft_model)
        merged_hz = generate_hz(merged, processor, state_tok, action_tok, image_size, args)
        print(f"generate_hz_merged={merged_hz:.2f}")
        print(f"actions_per_s_merged={merged_hz * args.chunk_size:.1f}")
        print(f"token_actions_per_s={merged_hz * args.chunk_size:.1f}")
        from course_lib.vla.oft import new_head

        oft_hz = generate_hz(merged, processor, state_tok, action_tok, image_size, args, head=new_head(merged))
        print(f"oft_actions_per_s={oft_hz * args.chunk_size:.1f}")
        for precision, megabytes in memory_table(folder).items():
            print(f"{precision}_footprint_mb={megabytes:.2f}")
    smolvla_report(args)
    return 0
