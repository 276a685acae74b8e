"""Benchmark deployment: what the policy server's process boundary costs, and the async control loop.

``python -m course_lib.bench deploy [--requests N] [--seconds S] [--delay-s D]`` prints ``name=value``
lines. Every observation is a 96×128 RGB front frame plus the 6 joints; everything runs in this one
process, so the numbers are the transport's, not the network's.

**The course's server** (:mod:`course_lib.deploy.server`, over a Unix socket):

- ``server_overhead_ms_p50`` / ``_p99``: round trip minus the policy's compute, measured by the
  client (``InferResult.transport_ms``) over ``--requests`` requests to a ``DummyPolicy`` without
  delay: encoding, the socket both ways, decoding, the server's checks;
- ``grpc_overhead_ms_p50`` / ``_p99``: the same requests to the same ``DummyPolicy``, over a Unix
  socket too, through :mod:`course_lib.deploy.grpc_transport` (the same messages as the bodies of
  gRPC calls): what HTTP/2 and gRPC's machinery add to the course's own framing;
- ``server_overhead_act_ms_p50`` / ``_p99`` and ``act_compute_ms_p50``: the same with a tiny,
  untrained ACT checkpoint (``LeRobotChunkPolicy``), the like-for-like comparison with LeRobot's.

**Overload** (``--overload-seconds``, ``--overload-clients``): many clients at once against one slow server
process; its ``overload_*`` lines are described in :mod:`course_lib.bench.deploy_overload` (and at the end of
``--help``).

**LeRobot's async inference** (``lerobot.async_inference``, gRPC), on the same ACT checkpoint:

- ``lerobot_async_overhead_ms_p50`` / ``_p99``, ``lerobot_async_compute_ms_p50``: LeRobot's own
  ``PolicyServer`` servicer on an in-process ``grpc.server`` (4 worker threads, as its ``serve()``
  starts it, ``inference_latency=0`` so that it adds no sleep of its own). A minimal client does per
  request what LeRobot's ``RobotClient`` does: pickle a ``TimedObservation`` (``must_go=True``, so the
  server never skips it as too similar to the last), stream it with ``SendObservations``, call
  ``GetActions`` and unpickle the chunk. Round trip minus the time inside the server's
  ``_predict_action_chunk`` (observation conversion and resize, pre-processor, model, post-processor:
  what ``LeRobotChunkPolicy.predict_chunk`` also does) is its overhead. LeRobot's ``RobotClient``
  runs the two calls on two threads and a real robot; the sequential client here measures the
  transport only.

**The control loop** (:class:`~course_lib.deploy.robot_client.ControlLoop`), ``--seconds`` on
``SimRobot`` in real time with a ``DummyPolicy`` of ``--delay-s`` per chunk of 30 (default 0.08 s:
12.5 Hz at best) and a request always in flight:

- ``effective_control_hz``: ticks with a fresh action per second from the first one on (30 if the chunks
  keep up); ``first_action_ms``: the wait for the first chunk, before it;
- ``policy_inference_hz``: answered requests per second (below ``1 / delay_s``);
- ``control_period_ms_p50`` / ``_p99``: the time between two ticks (33.3 ms at 30 Hz).

**The deployment guide's speed-ups** (:mod:`course_lib.deploy.speedups`), each ``_speedup`` the time
without it divided by the time with it (above 1: faster), and the two times beside it:

- ``lora_merge_speedup``: a LoRA VLA's chunk with the adapters merged into the weights vs kept apart
  (``lora_unmerged_ms_per_chunk``, ``lora_merged_ms_per_chunk``); a tiny untrained base with a random
  adapter unless ``--vla-folder`` names a LoRA run;
- ``act_int8_speedup``, ``act_int8_max_action_diff``: an ACT chunk with INT8 dynamic quantization of its
  linear layers vs fp32 (``act_fp32_ms_per_chunk``, ``act_int8_ms_per_chunk``), and the largest change of
  an action (joint units); the tiny ACT above unless ``--act-checkpoint`` names another;
- ``preallocated_inputs_speedup``: observation to tensors in buffers made once vs new tensors per call
  (``inputs_allocated_us``, ``inputs_preallocated_us``);
- ``cuda_graph_speedup``: the ACT's forward pass replayed as a CUDA graph vs eager; ``nan`` without a
  GPU, and ``cuda_graph_skipped`` says why.

``cpus`` and ``load_1min`` (taken first) tell a slow transport from a busy machine.
"""

from __future__ import annotations

import argparse
import logging
import os
import pickle  # only to speak LeRobot's own wire format, to a server this process starts itself
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from course_lib.bench import deploy_overload
from course_lib.deploy.client import PolicyClient
from course_lib.deploy.grpc_transport import GrpcPolicyClient, GrpcPolicyServer
from course_lib.deploy.policies import DummyPolicy, LeRobotChunkPolicy
from course_lib.deploy.robot_client import run_episode
from course_lib.deploy.robots import SimRobot
from course_lib.deploy.server import PolicyServer
from course_lib.deploy.speedups import (
    act_cuda_graph_timing, act_int8_timing, lora_merge_timing, preallocated_inputs_timing, tiny_lora_vla,
)
from course_lib.sim import task_for
from course_lib.sim.units import FEATURE_NAMES

CHUNK_SIZE = 30
IMAGE_SHAPE = (96, 128, 3)
WARM_UP_REQUESTS = 5
"""Not timed: the first requests connect, and the first ACT inference allocates its buffers."""
INSTRUCTION = task_for("red")
TRANSPORTS = {"course": (PolicyServer, PolicyClient), "grpc": (GrpcPolicyServer, GrpcPolicyClient)}
"""The server and client classes of each transport."""


def main(argv: list[str]) -> int:
    args = _parse(argv)
    _report("cpus", os.cpu_count())
    _report("load_1min", f"{os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench-deploy-") as scratch:  # short: a socket path has 107 bytes
        scratch = Path(scratch)
        socket_path = scratch / "policy.sock"
        _report_percentiles("server_overhead_ms", course_overhead_ms(DummyPolicy(CHUNK_SIZE), socket_path,
                                                                     args.requests)[0])
        _report("server_requests", args.requests)
        _report_percentiles("grpc_overhead_ms", course_overhead_ms(DummyPolicy(CHUNK_SIZE), socket_path,
                                                                   args.requests, transport="grpc")[0])
        _report_control_loop(socket_path, args)
        _report_overload(scratch, args)
        checkpoint = tiny_act_checkpoint(scratch / "act")
        overhead, compute = course_overhead_ms(LeRobotChunkPolicy(checkpoint), socket_path, args.requests)
        _report_percentiles("server_overhead_act_ms", overhead)
        _report("act_compute_ms_p50", f"{np.percentile(compute, 50):.2f}")
        _report_lerobot(checkpoint, scratch, args.requests)
        _report_speedups(args.act_checkpoint or checkpoint, args.vla_folder or tiny_lora_vla(scratch / "vla"))
    return 0


def _report_control_loop(socket_path: Path, args: argparse.Namespace) -> None:
    policy = DummyPolicy(CHUNK_SIZE, delay_s=args.delay_s)
    robot = SimRobot(seed=0, cube_color="red", image_size=IMAGE_SHAPE[:2], real_time=True)
    try:
        with PolicyServer(policy, socket_path=socket_path).start(), PolicyClient(socket_path=socket_path) as client:
            result = run_episode(client, robot, INSTRUCTION, seconds=args.seconds, stop_on_success=False,
                                 request_when_remaining=CHUNK_SIZE)  # always a request in flight
    finally:
        robot.close()
    _report("effective_control_hz", f"{result.effective_control_hz:.2f}")
    _report("first_action_ms", f"{1000 * result.first_action_s:.1f}")
    _report("policy_inference_hz", f"{result.policy_inference_hz:.2f}")
    _report("control_period_ms_p50", f"{result.control_period_ms_p50:.2f}")
    _report("control_period_ms_p99", f"{result.control_period_ms_p99:.2f}")
    _report("control_ticks", result.ticks)
    _report("control_holds", result.holds)
    _report("policy_delay_s", args.delay_s)


def _report_overload(scratch: Path, args: argparse.Namespace) -> None:
    """Many clients against one slow server process, asking for this benchmark's observations."""
    requests = deploy_overload.Requests(list(observations(4)), INSTRUCTION)
    lines = deploy_overload.overload_lines(scratch, args.overload_clients, args.overload_seconds, requests)
    for name, value in lines.items():
        _report(name, value)


def _report_lerobot(checkpoint: Path, scratch: Path, requests: int) -> None:
    """LeRobot's numbers, or ``nan`` and the reason in one line: never a number that was not measured."""
    try:
        overhead, compute = lerobot_async_overhead_ms(checkpoint, scratch, requests)
    except Exception as error:  # a LeRobot release whose async stack changed: say so, keep the other numbers
        _report("lerobot_async_overhead_ms_p50", "nan")
        _report("lerobot_async_error", f"{type(error).__name__}: {error}".replace("\n", " "))
        return
    _report_percentiles("lerobot_async_overhead_ms", overhead)
    _report("lerobot_async_compute_ms_p50", f"{np.percentile(compute, 50):.2f}")


# ── The course's server ─────────────────────────────────────────────────────────────────────


def observations(count: int) -> Iterator[dict[str, np.ndarray]]:
    """``count`` different observations (a frame that never changes would flatter any cache)."""
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, IMAGE_SHAPE, dtype=np.uint8) for _ in range(4)]
    for index in range(count):
        yield {"state": rng.uniform(-30, 30, 6).astype(np.float32), "front": frames[index % len(frames)]}


def course_overhead_ms(policy: DummyPolicy | LeRobotChunkPolicy, socket_path: Path, requests: int,
                       transport: str = "course") -> tuple[np.ndarray, np.ndarray]:
    """Per request: round trip minus compute, and compute (ms); ``transport`` serves ``policy`` on ``socket_path``."""
    server_class, client_class = TRANSPORTS[transport]
    overhead, compute = [], []
    with server_class(policy, socket_path=socket_path).start(), \
            client_class(socket_path=socket_path, timeout_s=30.0) as client:
        for index, observation in enumerate(observations(WARM_UP_REQUESTS + requests)):
            result = client.infer(observation, INSTRUCTION)
            if index >= WARM_UP_REQUESTS:
                overhead.append(result.transport_ms)
                compute.append(result.compute_ms)
    return np.array(overhead), np.array(compute)


def tiny_act_checkpoint(folder: Path) -> Path:
    """An untrained ACT of the course's smoke size, saved with its processors as training saves it.

    Its actions mean nothing, but it runs exactly the code a trained checkpoint runs, which is what
    a transport benchmark needs; building it takes a second, training one (plus its dataset) far more.
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies import get_policy_class, make_policy_config, make_pre_post_processors

    from course_lib.config import SIZES

    options = {**SIZES["smoke"].train["act"].policy_options, "chunk_size": CHUNK_SIZE, "n_action_steps": CHUNK_SIZE}
    config = make_policy_config("act", device="cpu", push_to_hub=False, pretrained_backbone_weights=None, **options)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (6,)),
                             "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, *IMAGE_SHAPE[:2]))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    joints = {"mean": np.zeros(6), "std": np.full(6, 30.0)}
    stats = {"observation.state": joints, "action": joints,
             "observation.images.front": {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.25)}}
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=stats)
    for part in (get_policy_class("act")(config), preprocessor, postprocessor):
        part.save_pretrained(folder)
    return folder


# ── LeRobot's async inference ───────────────────────────────────────────────────────────────


@contextmanager
def lerobot_logging_contained(folder: Path) -> Iterator[None]:
    """Import LeRobot's async server without its side effects on this process.

    Its logger is made when the module is imported: that replaces the handlers of the root logger
    and opens a log file under ``./logs``. Here the file goes to ``folder`` and the root logger
    gets its handlers back, so the server's per-request INFO lines stay quiet.
    """
    root = logging.getLogger()
    handlers, level, cwd = list(root.handlers), root.level, os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(cwd)
        for handler in set(root.handlers) - set(handlers):
            handler.close()
        root.handlers[:] = handlers
        root.setLevel(level)


def lerobot_async_overhead_ms(checkpoint: Path, scratch: Path, requests: int) -> tuple[np.ndarray, np.ndarray]:
    """Per request: round trip minus compute, and compute (ms), through LeRobot's gRPC policy server."""
    import grpc

    with lerobot_logging_contained(scratch):
        from lerobot.async_inference.configs import PolicyServerConfig
        from lerobot.async_inference.policy_server import PolicyServer as LeRobotPolicyServer
    from lerobot.transport import services_pb2_grpc
    from lerobot.transport.utils import grpc_channel_options

    servicer = LeRobotPolicyServer(PolicyServerConfig(host="127.0.0.1", fps=30, inference_latency=0.0))
    compute_s = _time_calls(servicer, "_predict_action_chunk")
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")  # 0: any free port
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", grpc_channel_options())
    try:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        _lerobot_handshake(stub, checkpoint)
        round_trips_s = [_lerobot_round_trip_s(stub, index, observation)
                         for index, observation in enumerate(observations(WARM_UP_REQUESTS + requests))]
    finally:
        channel.close()
        server.stop(grace=None)
    round_trips, compute = np.array(round_trips_s[WARM_UP_REQUESTS:]), np.array(compute_s[WARM_UP_REQUESTS:])
    return 1000 * (round_trips - compute), 1000 * compute


def _time_calls(instance: object, method: str) -> list[float]:
    """Wrap ``instance.method`` so that each call's duration (s) is appended to the returned list."""
    durations: list[float] = []
    inner: Callable = getattr(instance, method)

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            durations.append(time.perf_counter() - start)

    setattr(instance, method, timed)
    return durations


def _lerobot_handshake(stub, checkpoint: Path) -> None:
    """What ``RobotClient.start()`` sends: ``Ready``, then the policy to load, for an SO-100 with a front camera."""
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.transport import services_pb2
    from lerobot.utils.constants import OBS_STR
    from lerobot.utils.feature_utils import hw_to_dataset_features

    stub.Ready(services_pb2.Empty())
    hardware = {**{name: float for name in FEATURE_NAMES}, "front": IMAGE_SHAPE}
    features = hw_to_dataset_features(hardware, OBS_STR, use_video=False)
    policy = RemotePolicyConfig("act", str(checkpoint), features, CHUNK_SIZE, "cpu")
    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(policy)))


def _lerobot_round_trip_s(stub, timestep: int, observation: dict[str, np.ndarray]) -> float:
    """One observation to LeRobot's server and its chunk back, as ``RobotClient`` sends and receives them."""
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    raw = {**dict(zip(FEATURE_NAMES, observation["state"].tolist())), "front": observation["front"],
           "task": INSTRUCTION}
    start = time.perf_counter()
    timed = TimedObservation(timestamp=time.time(), timestep=timestep, observation=raw, must_go=True)
    stub.SendObservations(send_bytes_in_chunks(pickle.dumps(timed), services_pb2.Observation, silent=True))
    reply = stub.GetActions(services_pb2.Empty())
    chunk = pickle.loads(reply.data)  # LeRobot's format; safe only because this process started the server
    if len(chunk) != CHUNK_SIZE:
        raise RuntimeError(f"LeRobot's server answered {len(chunk)} actions, expected {CHUNK_SIZE}")
    return time.perf_counter() - start


# ── The speed-ups ───────────────────────────────────────────────────────────────────────────


def _report_speedups(act_checkpoint: Path, vla_folder: Path) -> None:
    lora = lora_merge_timing(vla_folder)
    _report("lora_merge_speedup", f"{lora.speedup:.3f}")
    _report("lora_unmerged_ms_per_chunk", f"{lora.baseline_ms:.2f}")
    _report("lora_merged_ms_per_chunk", f"{lora.faster_ms:.2f}")
    int8 = act_int8_timing(act_checkpoint)
    _report("act_int8_speedup", f"{int8.speedup:.3f}")
    _report("act_int8_max_action_diff", f"{int8.max_action_diff:.4f}")
    _report("act_fp32_ms_per_chunk", f"{int8.baseline_ms:.2f}")
    _report("act_int8_ms_per_chunk", f"{int8.faster_ms:.2f}")
    inputs = preallocated_inputs_timing()
    _report("preallocated_inputs_speedup", f"{inputs.speedup:.3f}")
    _report("inputs_allocated_us", f"{1000 * inputs.baseline_ms:.2f}")
    _report("inputs_preallocated_us", f"{1000 * inputs.faster_ms:.2f}")
    graph = act_cuda_graph_timing(act_checkpoint)
    _report("cuda_graph_speedup", f"{graph.speedup:.3f}" if graph.skipped is None else "nan")
    if graph.skipped is not None:
        _report("cuda_graph_skipped", graph.skipped)


# ── Output ──────────────────────────────────────────────────────────────────────────────────


def _report(name: str, value: object) -> None:
    print(f"{name}={value}", flush=True)


def _report_percentiles(name: str, values_ms: np.ndarray) -> None:
    _report(f"{name}_p50", f"{np.percentile(values_ms, 50):.3f}")
    _report(f"{name}_p99", f"{np.percentile(values_ms, 99):.3f}")


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m course_lib.bench deploy", description=__doc__,
                                     epilog=deploy_overload.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=500, help="timed requests per transport")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the control-loop run")
    parser.add_argument("--delay-s", type=float, default=0.08, help="the dummy policy's seconds per chunk in "
                                                                    "the control-loop run (0.08: 12.5 Hz at best)")
    parser.add_argument("--overload-clients", type=int, default=50, help="clients asking at once in the overload run")
    parser.add_argument("--overload-seconds", type=float, default=3.0, help="length of the overload run")
    parser.add_argument("--act-checkpoint", type=Path, help="time the INT8 and CUDA-graph speed-ups on this ACT "
                                                            "(default: the tiny untrained one)")
    parser.add_argument("--vla-folder", type=Path, help="time the LoRA merge on this LoRA VLA run "
                                                        "(default: a tiny untrained one)")
    args = parser.parse_args(argv)
    if args.requests < 1 or args.seconds <= 0 or args.delay_s < 0:
        parser.error("--requests must be at least 1, --seconds positive and --delay-s not negative")
    if args.overload_clients < 1 or args.overload_seconds <= 0:
        parser.error("--overload-clients must be at least 1 and --overload-seconds positive")
    return args
