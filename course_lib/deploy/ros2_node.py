"""The policy server on a ROS 2 robot: a camera and the joint states in, joint commands out, at 30 Hz.

On a rig driven by ROS 2 the arm is not a LeRobot ``Robot`` but a set of topics. This node connects
them to the course's policy server (:mod:`course_lib.deploy.server`) exactly as the control loop of
:mod:`course_lib.deploy.robot_client` does: asynchronous chunks in a ``ChunkQueue``, every command
through the ``SafetyFilter`` and its watchdog, a hold whenever nothing fresh is planned.

==========================  ======================================================================
``/camera/image_raw``       ``sensor_msgs/Image``, rgb8 or bgr8, at the size the policy was trained on
``/joint_states``           ``sensor_msgs/JointState``: positions in radians, names = ``MOTOR_NAMES``
``/so100/joint_commands``   ``std_msgs/Float64MultiArray``: six targets in radians, ``MOTOR_NAMES`` order
==========================  ======================================================================

Why ``Float64MultiArray`` and not ``trajectory_msgs/JointTrajectory``: the node streams one target per
tick, already limited by the safety filter to a small step, which is what ros2_control's
``position_controllers/JointGroupPositionController`` takes (configure its joints in ``MOTOR_NAMES``
order). A ``JointTrajectoryController`` would plan and interpolate a new trajectory 30 times a second,
each one replacing the last: latency and a second smoother the safety filter knows nothing about.

Units on the ROS side are the simulator's, which are ROS's: radians for every joint, the gripper as
its jaw angle (0 closed, pi/2 fully open = LeRobot's 100). The policy sees LeRobot units, converted
here with :mod:`course_lib.sim.units`. A real arm's driver must put each joint's zero where LeRobot's
calibration puts it (the middle of its range), or the policy's degrees mean other poses.

Everything except :func:`make_node` and :func:`main` is plain Python and runs without ROS (the tests do
exactly that): the message conversions, and :class:`Ros2Bridge`, which holds the control logic. The
node itself only hands each message's fields to the bridge and publishes what its timer returns.

NOT RUN ON ROS: the machines that wrote this course have no ROS 2. Get it with RoboStack
(``conda env create -f environment-ros2.yml``), then, with the policy server running::

    python -m course_lib.deploy.ros2_node --socket /tmp/policy.sock \\
        --instruction "pick the red cube and place it in the bin" --ros-args -r /joint_states:=/so100/joint_states
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from course_lib import cli
from course_lib.deploy.chunking import AGGREGATIONS, ChunkQueue, EmaSmoother
from course_lib.deploy.client import InferResult, PolicyClient
# The control loop's own inference thread: requests that never block a tick, an outage said once.
from course_lib.deploy.inference_thread import DEFAULT_REQUEST_WHEN_REMAINING, InferenceThread, raise_if_failed
from course_lib.deploy.listening import TOKEN_ENVIRONMENT
from course_lib.deploy.robots import DEFAULT_FPS, Observation
from course_lib.deploy.safety import SafeAction, SafetyFilter
from course_lib.sim.units import MOTOR_NAMES, lerobot_to_sim, sim_to_lerobot

IMAGE_ENCODINGS = ("rgb8", "bgr8")
MAX_INPUT_AGE_S = 0.5
"""A camera frame or joint state older than this is not sent to the policy: a crashed camera driver
must not leave the policy steering by its last frame. The arm then finishes what is planned and holds."""
ROS_ARGS = "--ros-args"
NO_ROS = ("error: ROS 2 is not installed in this environment (no rclpy); create the RoboStack one with "
          "`conda env create -f environment-ros2.yml`, `conda activate so100-ros2`, then run this again")

logger = logging.getLogger(__name__)


# ── Messages as plain values ────────────────────────────────────────────────────────────────


def image_msg_to_array(height: int, width: int, encoding: str, data: Any, step: int) -> np.ndarray:
    """A ``sensor_msgs/Image``'s fields as an ``(height, width, 3)`` RGB uint8 array (a copy).

    ``data`` is the message's bytes (rclpy gives ``bytes`` or ``array.array('B')``). ``step`` is the
    length of one row in bytes: drivers may pad each row beyond ``width * 3`` for alignment, and that
    padding must be cut off row by row, not read as pixels of the next row.
    """
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"camera images in {encoding!r} are not supported, only {' and '.join(IMAGE_ENCODINGS)}: "
                         "set the camera driver's pixel format (or republish the topic) to rgb8")
    row_bytes = width * 3
    if step < row_bytes:
        raise ValueError(f"the image's step of {step} bytes is shorter than a row of {width} pixels x 3 bytes "
                         f"({row_bytes}): the message is malformed")
    buffer = np.frombuffer(data, dtype=np.uint8)
    if buffer.size < height * step:
        raise ValueError(f"the image has {buffer.size} bytes of data, but {height} rows of {step} bytes need "
                         f"{height * step}: the message is malformed")
    image = buffer[: height * step].reshape(height, step)[:, :row_bytes].reshape(height, width, 3)
    return (image[..., ::-1] if encoding == "bgr8" else image).copy()  # the frame outlives the message


def joint_state_to_lerobot(names: Sequence[str], positions_rad: Sequence[float]) -> np.ndarray:
    """A ``sensor_msgs/JointState``'s names and positions (radians) as six joints in LeRobot units.

    A JointState may list its joints in any order, so they are matched by name; every SO-100 motor
    must be there once, and nothing else.
    """
    names = list(names)
    if len(names) != len(positions_rad):
        raise ValueError(f"the joint state has {len(names)} names but {len(positions_rad)} positions")
    if sorted(names) != sorted(MOTOR_NAMES):
        missing = [name for name in MOTOR_NAMES if name not in names]
        unexpected = [name for name in names if name not in MOTOR_NAMES or names.count(name) > 1]
        raise ValueError(f"the joint state's names do not match the SO-100's (missing {missing}, unknown or "
                         f"repeated {unexpected}): publish exactly {list(MOTOR_NAMES)}, or rename the joints in "
                         "the arm driver's configuration")
    by_name = dict(zip(names, positions_rad))
    return sim_to_lerobot(np.array([by_name[name] for name in MOTOR_NAMES], dtype=np.float64))


def lerobot_to_command(action: np.ndarray) -> list[float]:
    """Six joints in LeRobot units as the radians a ``Float64MultiArray`` command carries."""
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (len(MOTOR_NAMES),):
        raise ValueError(f"a command needs one value per joint {list(MOTOR_NAMES)}, got shape {action.shape}")
    return lerobot_to_sim(action).tolist()


# ── The control logic ───────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class JointCommand:
    """What the node publishes this tick, and how it came about."""

    positions_rad: list[float]
    """Six targets in ``MOTOR_NAMES`` order, ready for ``Float64MultiArray.data``."""
    hold: bool
    """No fresh action this tick: the last command again (or the watchdog's hold)."""
    interventions: tuple[str, ...]
    """The kinds of safety intervention this tick (``"velocity"``, ``"watchdog"``...)."""


class Ros2Bridge:
    """The node's control logic in plain Python: feed it messages' values, call ``on_timer`` at 30 Hz.

    Each tick executes the action planned for it, or holds; the inference thread asks the server
    for the next chunk (with the newest frame and joints) when fewer than ``request_when_remaining``
    steps are planned, and only while the newest frame and joint state are at most ``MAX_INPUT_AGE_S``
    old. A server that cannot be reached makes the arm hold until it answers again; a server that
    refuses raises :class:`~course_lib.deploy.client.ServerError` from ``on_timer``.
    Unlike the simulator, a real arm reports no contact force, so there is no contact e-stop here.

    Not thread-safe beyond the inference thread: call ``on_*`` from one thread, as rclpy's default
    single-threaded executor does. ``close()`` (or leaving a ``with`` block) stops the inference thread.
    """

    def __init__(self, client: PolicyClient, instruction: str, safety: SafetyFilter | None = None,
                 camera: str = "front", aggregation: str = "latest",
                 request_when_remaining: int = DEFAULT_REQUEST_WHEN_REMAINING, ema_alpha: float | None = None,
                 say: Callable[[str], None] = logger.warning):
        if request_when_remaining < 1:
            raise ValueError(f"request_when_remaining must be at least 1 (ask when fewer steps are planned), "
                             f"got {request_when_remaining}")
        self.safety = safety if safety is not None else SafetyFilter()
        self.camera, self.request_when_remaining = camera, request_when_remaining
        self.queue = ChunkQueue(aggregation)
        self.smoother = EmaSmoother(ema_alpha) if ema_alpha is not None else None
        self._queue_lock = threading.Lock()  # the inference thread adds, on_timer pops
        self._frame: np.ndarray | None = None
        self._joints: np.ndarray | None = None
        self._received_s = {"image": -np.inf, "joints": -np.inf}
        self._hold: np.ndarray | None = None
        self._step = 0
        self._inference = InferenceThread(client, instruction, self._add_chunk, say)

    @property
    def server_down(self) -> bool:
        return self._inference.server_down

    def on_image(self, height: int, width: int, encoding: str, data: Any, step: int, received_s: float) -> None:
        """A camera message's fields, and when it arrived (the node's clock, as ``on_timer``'s)."""
        self._frame = image_msg_to_array(height, width, encoding, data, step)
        self._received_s["image"] = received_s

    def on_joint_state(self, names: Sequence[str], positions_rad: Sequence[float], received_s: float) -> None:
        """A joint state message's names and positions (radians), and when it arrived."""
        self._joints = joint_state_to_lerobot(names, positions_rad)
        self._received_s["joints"] = received_s

    def on_timer(self, now_s: float) -> JointCommand | None:
        """The command for this tick; ``None`` until a frame and a joint state have arrived.

        Publishing nothing before then leaves the arm where its own controller holds it.
        """
        raise_if_failed(self._inference)
        if self._frame is None or self._joints is None:
            return None
        if self._hold is None:
            self._hold = self._joints.copy()  # latched once, as the control loop does: no sag
        step, self._step = self._step, self._step + 1
        with self._queue_lock:
            planned = self.queue.remaining(step)
            fresh = self.queue.pop(step)
        if planned < self.request_when_remaining and self._inputs_are_recent(now_s):
            self._inference.offer(self._observation(), step)
        safe = self._safe(fresh, now_s)
        self._hold = safe.action
        return JointCommand(lerobot_to_command(safe.action), fresh is None,
                            tuple(intervention.kind for intervention in safe.interventions))

    def close(self) -> None:
        self._inference.close()

    def __enter__(self) -> Ros2Bridge:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _safe(self, fresh: np.ndarray | None, now_s: float) -> SafeAction:
        """The fresh action through the safety filter, or the hold (the watchdog's, once it fires)."""
        if fresh is None:
            return self.safety.watchdog(now_s) or SafeAction(self._hold.copy())
        if self.smoother is not None:
            fresh = self.smoother.smooth(fresh)
        return self.safety.filter(fresh, self._joints, now_s)

    def _inputs_are_recent(self, now_s: float) -> bool:
        return all(now_s - received <= MAX_INPUT_AGE_S for received in self._received_s.values())

    def _observation(self) -> Observation:
        return {"state": self._joints.astype(np.float32), self.camera: self._frame}

    def _add_chunk(self, result: InferResult, observation_step: int) -> None:
        """Called on the inference thread: the chunk answers the observation of ``observation_step``."""
        with self._queue_lock:
            self.queue.add(result.chunk, observation_step)


# ── The ROS 2 node (needs rclpy) ────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class Topics:
    """The node's three topics; remap them here or with ``--ros-args -r OLD:=NEW``."""

    image: str = "/camera/image_raw"
    joint_states: str = "/joint_states"
    commands: str = "/so100/joint_commands"


def make_node(bridge: Ros2Bridge, topics: Topics, fps: int = DEFAULT_FPS):
    """An rclpy node that passes every message's fields to ``bridge`` and publishes its commands.

    Camera and joint states are subscribed with the sensor-data QoS (best effort): a reliable
    subscription receives nothing from the best-effort publishers many camera drivers use. The
    command publisher keeps one message: a late command is never worth sending after a newer one.
    """
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import Float64MultiArray

    node = Node("so100_policy")
    publisher = node.create_publisher(Float64MultiArray, topics.commands, 1)

    def now_s() -> float:
        return node.get_clock().now().nanoseconds * 1e-9

    def on_image(message: Image) -> None:
        bridge.on_image(message.height, message.width, message.encoding, message.data, message.step, now_s())

    def on_joint_state(message: JointState) -> None:
        bridge.on_joint_state(message.name, message.position, now_s())

    def on_timer() -> None:
        command = bridge.on_timer(now_s())
        if command is not None:
            publisher.publish(Float64MultiArray(data=command.positions_rad))

    node.create_subscription(Image, topics.image, on_image, qos_profile_sensor_data)
    node.create_subscription(JointState, topics.joint_states, on_joint_state, qos_profile_sensor_data)
    node.create_timer(1.0 / fps, on_timer)
    return node


def build_parser() -> argparse.ArgumentParser:
    parser = cli.parser("Drive a ROS 2 SO-100 with the policy server's chunks (see course_lib.deploy.ros2_node). "
                        f"ROS's own arguments (remapping, parameters) go after {ROS_ARGS}.",
                        prog="python -m course_lib.deploy.ros2_node")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--socket", type=Path, help="the policy server's Unix socket")
    where.add_argument("--tcp", metavar="HOST:PORT", help="the policy server's TCP address")
    parser.add_argument("--token", default=os.environ.get(TOKEN_ENVIRONMENT),
                        help=f"the server's shared token, if it has one (default: ${TOKEN_ENVIRONMENT})")
    parser.add_argument("--instruction", required=True, help="e.g. 'pick the red cube and place it in the bin'")
    parser.add_argument("--image-topic", default=Topics.image, help=f"sensor_msgs/Image (default {Topics.image})")
    parser.add_argument("--joint-state-topic", default=Topics.joint_states,
                        help=f"sensor_msgs/JointState (default {Topics.joint_states})")
    parser.add_argument("--command-topic", default=Topics.commands,
                        help=f"std_msgs/Float64MultiArray (default {Topics.commands})")
    parser.add_argument("--fps", type=cli.at_least(1), default=DEFAULT_FPS, help="control ticks per second")
    parser.add_argument("--aggregation", choices=AGGREGATIONS, default="latest",
                        help="how overlapping chunks are combined (see course_lib.deploy.chunking)")
    parser.add_argument("--request-when-remaining", type=cli.at_least(1), default=DEFAULT_REQUEST_WHEN_REMAINING,
                        help="ask for the next chunk when fewer steps than this are planned")
    parser.add_argument("--ema-alpha", type=float, help="smooth the actions (0-1, 1 = none); default: no smoothing")
    parser.add_argument("--timeout-s", type=float, default=1.0, help="how long to wait for the server's answer")
    return parser


def main(argv: list[str]) -> int:
    ours, ros_args = _split_ros_args(argv)
    args = build_parser().parse_args(ours)
    try:
        import rclpy
    except ImportError:
        print(NO_ROS, file=sys.stderr)
        return cli.USAGE_ERROR
    from rclpy.logging import get_logger

    rclpy.init(args=["ros2_node", *ros_args])
    topics = Topics(args.image_topic, args.joint_state_topic, args.command_topic)
    say = get_logger("so100_policy").warning
    with PolicyClient(socket_path=args.socket, tcp=args.tcp, token=args.token, timeout_s=args.timeout_s) as client, \
            Ros2Bridge(client, args.instruction, aggregation=args.aggregation, ema_alpha=args.ema_alpha,
                       request_when_remaining=args.request_when_remaining, say=say) as bridge:
        node = make_node(bridge, topics, args.fps)
        try:
            rclpy.spin(node)
        except KeyboardInterrupt:
            pass
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
    return 0


def _split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """This program's arguments, and ROS's (from ``--ros-args`` on), which go to ``rclpy.init``."""
    if ROS_ARGS not in argv:
        return argv, []
    split = argv.index(ROS_ARGS)
    return argv[:split], argv[split:]


if __name__ == "__main__":
    sys.exit(cli.run(main))
