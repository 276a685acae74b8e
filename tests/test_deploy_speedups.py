"""The deployment speed-ups keep the policy's answers, and the course's VLA can be served.

Every model here is tiny and untrained (built in seconds); no test asserts a duration, only that the
faster variant computes what the plain one does (exactly, or within a documented tolerance).
"""

from __future__ import annotations

import gc
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from course_lib.bench import deploy as deploy_bench
from course_lib.bench.deploy import tiny_act_checkpoint
from course_lib.deploy.client import PolicyClient
from course_lib.deploy.policies import load_chunk_policy
from course_lib.deploy.server import PolicyServer
from course_lib.deploy.speedups import (
    INSTRUCTION, INT8_TOLERANCE, PreallocatedInputs, act_chunk_function, act_cuda_graph_timing, allocated_inputs,
    lora_merge_timing, observations, quantize_int8, tiny_lora_vla,
)
from course_lib.evaluate import load_policy
from course_lib.vla.policy import VLAPolicy


@pytest.fixture(autouse=True)
def models_freed_at_once():
    """Collect each test's models when it ends: collecting their many objects later would pause whichever
    test runs then, and the control loop's tests count ticks in real time."""
    yield
    gc.collect()


@pytest.fixture(scope="module")
def act_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_act_checkpoint(tmp_path_factory.mktemp("act") / "act")


@pytest.fixture(scope="module")
def lora_vla(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_lora_vla(tmp_path_factory.mktemp("vla"))


def test_an_int8_act_gives_finite_chunks_close_to_fp32(act_checkpoint):
    policy, preprocessor, postprocessor = load_policy(act_checkpoint)
    quantized = quantize_int8(policy)
    assert any(isinstance(module, torch.ao.nn.quantized.dynamic.Linear) for module in quantized.modules())
    assert not any(isinstance(module, torch.ao.nn.quantized.dynamic.Linear) for module in policy.modules())  # a copy
    fp32, int8 = (act_chunk_function(model, preprocessor, postprocessor) for model in (policy, quantized))
    for observation in observations(4):
        exact, approximate = fp32(observation), int8(observation)
        assert approximate.shape == exact.shape == (deploy_bench.CHUNK_SIZE, 6)
        assert np.isfinite(approximate).all()
        assert np.max(np.abs(approximate - exact)) <= INT8_TOLERANCE


def test_merged_and_separate_lora_adapters_give_the_same_chunks(lora_vla):
    assert lora_merge_timing(lora_vla, repeats=2).max_action_diff == 0.0
    base = VLAPolicy.from_folder(lora_vla.parent / "base")
    adapted = VLAPolicy.from_folder(lora_vla)
    observation = observations(1)[0]
    frames, states = observation["front"][None], observation["state"][None]
    # The random adapter changes the actions: merging one that changes nothing would prove nothing.
    assert not np.array_equal(base.generate(frames, [INSTRUCTION], states),
                              adapted.generate(frames, [INSTRUCTION], states))


def test_preallocated_inputs_are_the_allocated_tensors_in_reused_buffers():
    keys = ["observation.images.front", "observation.images.wrist"]
    preallocated = PreallocatedInputs(keys)
    batches = []
    for observation in observations(3):
        expected, reused = allocated_inputs(observation, keys), preallocated(observation)
        for key in ("observation.state", *keys):
            assert torch.equal(reused[key], expected[key])
            assert reused[key].stride()[1:] == expected[key].stride()[1:]  # the same memory layout (batch of 1)
        assert reused["task"] == expected["task"]
        batches.append(reused)
    assert batches[0]["observation.images.front"] is batches[-1]["observation.images.front"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="on a GPU the graph is captured: run the deploy benchmark")
def test_cuda_graphs_are_skipped_without_a_gpu_and_say_why(act_checkpoint):
    timing = act_cuda_graph_timing(act_checkpoint)
    assert "no CUDA device" in timing.skipped and np.isnan(timing.speedup)


def test_the_benchmark_prints_every_speedup(act_checkpoint, lora_vla, capsys):
    deploy_bench._report_speedups(act_checkpoint, lora_vla)
    printed = dict(line.split("=", 1) for line in capsys.readouterr().out.splitlines() if "=" in line)
    for name in ("lora_merge_speedup", "act_int8_speedup", "act_int8_max_action_diff", "preallocated_inputs_speedup"):
        assert float(printed[name]) > 0, printed
    assert float(printed["act_int8_max_action_diff"]) <= INT8_TOLERANCE


def test_the_course_vla_is_served_chunk_by_chunk(lora_vla):
    policy = load_chunk_policy("vla", lora_vla)  # a LoRA run, served as LeRobot's course_vla policy
    observation = observations(1)[0]  # a 96x128 frame: the VLA resizes it to its own size
    with tempfile.TemporaryDirectory(prefix="deploy-vla-") as folder:
        socket_path = Path(folder) / "policy.sock"
        with PolicyServer(policy, socket_path=socket_path).start(), \
                PolicyClient(socket_path=socket_path, timeout_s=30.0) as client:
            assert client.health()["chunk_size"] == policy.chunk_size == 10
            chunk = client.infer(observation, INSTRUCTION).chunk
    assert chunk.shape == (10, 6) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
