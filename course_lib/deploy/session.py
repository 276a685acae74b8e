"""The deployment as notebook 06 runs it: the course's policy, a server in this process, a crash mid-episode.

Why this module: each function here strings the deployment's pieces together for one lesson of the
notebook, and a script can do the same; the pieces themselves live in modules of their own.

* :func:`ensure_policy` finds the camera ACT of notebook 04, or records and trains it at the current scale.
* :func:`serving_in_process` serves a policy from a thread of this process (no seconds spent loading
  LeRobot in a new one), its error log kept out of the notebook.
* :func:`crash_and_restart` kills the server in the middle of an episode and starts it again.
* ``EPISODE_SECONDS`` and ``BENCH_REQUESTS``: how long the notebook's episodes and benchmarks run per scale.

Elsewhere: the server as a child process in :mod:`course_lib.deploy.server_process`; policies that
misbehave on purpose and a client without a server in :mod:`course_lib.deploy.fakes`; the numbers read
from an episode (:func:`~course_lib.deploy.trace.timing_summary`,
:func:`~course_lib.deploy.trace.intervention_table`) in :mod:`course_lib.deploy.trace`.

``python -m course_lib.deploy.session`` is the server's command line plus ``--min-compute-s`` (any
policy), ``--fault`` and ``--fault-every``:
:func:`~course_lib.deploy.server_process.start_server_process` runs it instead of the server only when
one of those is asked for.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from course_lib import cli
from course_lib.config import CourseConfig, load_config
from course_lib.deploy.client import PolicyClient
from course_lib.deploy.fakes import FAULTS, wrap_policy
from course_lib.deploy.policies import ChunkPolicy, load_chunk_policy
from course_lib.deploy.server import PolicyServer, build_parser, serve_until_interrupted
from course_lib.deploy.server_process import (
    SESSION_MODULE, ServerFailed, ServerProcess, default_socket_path, remove_private_folder,
)
from course_lib.deploy.service import LOGGER_NAME

EPISODE_SECONDS = {"smoke": 3.0, "workshop": 10.0, "full": 10.0}
"""Length of one deployed episode per course scale (10 s: the simulator's evaluation episodes are 300 ticks)."""
BENCH_REQUESTS = {"smoke": 50, "workshop": 500, "full": 500}
"""Timed requests per transport of ``python -m course_lib.bench deploy`` when a notebook runs it (500: its default)."""


# ── The course's policy ─────────────────────────────────────────────────────────────────────


def camera_run_dir(config: CourseConfig) -> Path:
    """Where notebook 04 trains its camera ACT (``camera_run`` there): one run per scale."""
    return config.checkpoints_dir / f"act_camera_{config.scale}"


def ensure_policy(config: CourseConfig | None = None, progress: bool = True) -> Path:
    """The camera ACT checkpoint of notebook 04 (its ``pretrained_model`` folder); trained first if missing.

    If notebook 04 ran at this scale (or is still running), its best checkpoint so far is returned.
    Otherwise this does what notebook 04 does, with the same settings and into the same run folder,
    so notebook 04 later finds the run done: record the single-task dataset (the red cube) if it is
    missing, then train ACT on the front camera and the joint state at ``config.scale``. At smoke
    scale that takes seconds; at workshop scale it is notebook 04's recording and training (about 45
    minutes on a 2-core CPU).
    """
    from course_lib.evaluate import resolve_checkpoint
    from course_lib.record import ensure_demonstrations
    from course_lib.train import CAMERA_FEATURES, preset, train

    config = config or load_config()
    run_dir = camera_run_dir(config)
    try:
        return resolve_checkpoint(run_dir)
    except FileNotFoundError:
        pass
    dataset_root, _ = ensure_demonstrations(config, colors=("red",), progress=progress)
    run = preset(config.scale, "act", dataset_root, run_dir, features=CAMERA_FEATURES, seed=config.seed)
    result = train(run)
    if result.best_checkpoint is None:
        raise RuntimeError(f"training the camera ACT in {run_dir} kept no checkpoint ({result.stop_reason}): "
                           f"{result.message or 'see its log'}")
    return resolve_checkpoint(run_dir)


# ── A server in this process ────────────────────────────────────────────────────────────────


@contextmanager
def serving_in_process(policy: ChunkPolicy, socket_path: str | Path | None = None, timeout_s: float = 5.0,
                       log_dir: str | Path | None = None) -> Iterator[PolicyClient]:
    """Serve ``policy`` from a thread of this process and yield a client for it; stop the server after.

    The same :class:`~course_lib.deploy.server.PolicyServer` and socket as the separate process, without
    the seconds a new process needs to load LeRobot: for quick experiments with many policies (faults).
    What the server logs (a policy that raised, with its traceback) goes to
    ``policy_server_in_process.log`` in ``log_dir`` (default: the workspace's logs), not to the notebook.
    """
    made_here = socket_path is None
    socket_path = Path(socket_path) if socket_path is not None else default_socket_path()
    folder = Path(log_dir) if log_dir is not None else load_config().logs_dir
    folder.mkdir(parents=True, exist_ok=True)
    server_logger = logging.getLogger(LOGGER_NAME)
    handler = logging.FileHandler(folder / "policy_server_in_process.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    propagate = server_logger.propagate
    server_logger.addHandler(handler)
    server_logger.propagate = False
    try:
        with PolicyServer(policy, socket_path=socket_path).start(), \
                PolicyClient(socket_path=socket_path, timeout_s=timeout_s) as client:
            yield client
    finally:
        server_logger.removeHandler(handler)
        server_logger.propagate = propagate
        handler.close()
        if made_here:
            remove_private_folder(socket_path)


# ── A crash in the middle of an episode ─────────────────────────────────────────────────────


def crash_and_restart(server: ServerProcess, client: PolicyClient, robot: Any, instruction: str,
                      crash_after_s: float = 1.0, resume_for_s: float = 2.0, max_s: float = 120.0,
                      **loop_options: Any) -> tuple[Any, ServerProcess]:
    """An episode in which ``server`` is killed (SIGKILL, as a crash) and started again at once.

    The loop runs on: it executes what is left of the queue, holds, and resumes when the new server
    answers. The episode ends ``resume_for_s`` after the first fresh action from the new server (or
    at ``max_s``), so however long the new process takes to load the model, the resume is in the
    trace. Returns the episode's :class:`~course_lib.deploy.trace.EpisodeResult` and the new
    server. ``loop_options`` go to :class:`~course_lib.deploy.robot_client.ControlLoop`.
    """
    # Imported here, as before: ``python -m course_lib.deploy.session`` serves a policy and needs no simulator.
    from course_lib.deploy.robot_client import ControlLoop
    from course_lib.deploy.safety import SafetyFilter
    from course_lib.deploy.trace import summarize

    fps = loop_options.pop("fps", 30)
    crash_step, resume_ticks = round(crash_after_s * fps), round(resume_for_s * fps)
    state: dict[str, Any] = {"replacement": None, "down_seen": False, "fresh_after": 0}

    def on_tick(observation: dict[str, np.ndarray], tick: Any) -> None:
        if tick.step == crash_step:
            server.kill()
            state["replacement"] = server.respawn(wait=False)
        state["down_seen"] |= tick.server_down
        if state["down_seen"] and not tick.server_down and not tick.hold:
            state["fresh_after"] += 1

    def until() -> bool:
        replacement = state["replacement"]
        if replacement is not None and not replacement.alive:
            raise ServerFailed(replacement._failure(f"exited with status {replacement.process.returncode} "
                                                    "while the episode waited for it"))
        return state["fresh_after"] >= resume_ticks

    loop = ControlLoop(client, loop_options.pop("safety", None) or SafetyFilter(), robot, fps=fps,
                       on_tick=on_tick, **loop_options)
    trace = loop.run(instruction, max_steps=round(max_s * fps), until=until)
    if state["replacement"] is None:
        raise ValueError(f"the episode ended before the crash at {crash_after_s:g} s: crash earlier")
    return summarize(trace, robot.success()), state["replacement"]


# ── Command line ────────────────────────────────────────────────────────────────────────────


def main(argv: Sequence[str]) -> int:
    parser = build_parser()
    parser.prog = f"python -m {SESSION_MODULE}"
    parser.description = ("Serve a policy as python -m course_lib.deploy.server does, slowed down or with faults "
                          "injected (for demonstrations and tests; never on a real arm).")
    parser.add_argument("--min-compute-s", type=float, default=0.0,
                        help="every chunk takes at least this long (imitates a slower model)")
    parser.add_argument("--fault", choices=FAULTS, help="inject this fault into every --fault-every-th chunk")
    parser.add_argument("--fault-every", type=int, default=3, help="which chunks are faulty (default: every 3rd)")
    args = parser.parse_args(list(argv))
    policy = wrap_policy(load_chunk_policy(args.kind, args.policy, delay_s=args.delay_s), args.min_compute_s,
                         args.fault, args.fault_every)
    return serve_until_interrupted(policy, args, note=f", at least {args.min_compute_s:g} s per chunk,")


if __name__ == "__main__":
    sys.exit(cli.run(main))
