"""What the policy server can serve: any model that turns one observation into a chunk of actions.

Every policy is wrapped in one small interface, :class:`ChunkPolicy`, so the server never needs to
know whether ACT, SmolVLA or the course's VLA sits behind it; and every trained model, the course's VLA
included (as LeRobot's policy type ``course_vla``), is loaded by one wrapper, :class:`LeRobotChunkPolicy`.
A policy also says which observation it needs (:attr:`ChunkPolicy.features`): the server checks every
request against it, so a camera at the wrong resolution is refused with a sentence that says so, not
answered with nonsense actions.

Models are imported inside the loaders only: the server's ``--help`` and the dummy policy start
instantly, and a robot-side program that imports :func:`feature_differences` needs no torch.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

N_JOINTS = 6
"""SO-100: five arm joints in degrees, then the gripper in 0-100."""
POLICY_KINDS = ("act", "vla", "dummy")
ANY_SIZE = None
"""A shape entry that accepts any size (a VLA resizes camera frames itself)."""

Features = dict[str, dict[str, Any]]
"""Observation name -> ``{"dtype": "uint8", "shape": [96, 128, 3]}`` (JSON-friendly, sent as is)."""


class ChunkPolicy(Protocol):
    """A model the server can serve: one observation and instruction in, ``(chunk_size, 6)`` actions out."""

    features: Features
    """The observation it needs, e.g. ``{"state": {"dtype": "float32", "shape": [6]}, "front": ...}``."""
    chunk_size: int

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """``(chunk_size, 6)`` float32 actions in joint units (LeRobot degrees; gripper 0-100)."""


class DummyPolicy:
    """A stand-in with no model: the chunk is the state plus a small ramp, after ``delay_s`` seconds.

    Deterministic, so a test can check that the chunk arrived bit for bit; the delay imitates a slow
    model, so a benchmark can separate transport time from compute time.
    """

    name = "dummy"

    def __init__(self, chunk_size: int = 10, delay_s: float = 0.0, image_shape: tuple[int, int, int] = (96, 128, 3)):
        self.chunk_size, self.delay_s = chunk_size, delay_s
        self.features = {"state": {"dtype": "float32", "shape": [N_JOINTS]},
                         "front": {"dtype": "uint8", "shape": list(image_shape)}}

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        time.sleep(self.delay_s)
        ramp = 0.1 * np.arange(1, self.chunk_size + 1, dtype=np.float32)[:, None]
        return (observation["state"][None, :] + ramp).astype(np.float32)


class LeRobotChunkPolicy:
    """Any LeRobot policy folder -- ACT, Diffusion, SmolVLA (a LoRA one merged), the course's VLA exported as
    ``course_vla`` -- with its saved processors.

    Built on :class:`course_lib.rollout.LeRobotBatchPolicy`, so the server feeds the model exactly as
    the course's evaluation does: the ``front`` frame goes to every camera the policy was trained with.
    A policy that resizes camera frames itself (``resizes_camera_frames``: the course's VLA) takes any size.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        from course_lib.rollout import LeRobotBatchPolicy

        self.batch_policy = LeRobotBatchPolicy(Path(checkpoint), device)
        policy = self.batch_policy.policy
        self.name = policy.config.type
        self.chunk_size = _predicted_steps(policy)
        self.features = lerobot_features(policy.config.input_features,
                                         any_image_size=getattr(policy, "resizes_camera_frames", False))

    def predict_chunk(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        batch = {name: array[None] for name, array in observation.items()}
        return self.batch_policy.chunk(batch, [instruction])[0]


def load_chunk_policy(kind: str, path: str | Path | None = None, delay_s: float = 0.0) -> ChunkPolicy:
    """The policy to serve: ``act`` (any LeRobot policy folder), ``vla`` (a course VLA: a run, a model folder such
    as ``data/vla_base``, or the folder ``course_lib.vla.lerobot_policy.export`` wrote) or ``dummy``."""
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; kinds: {', '.join(POLICY_KINDS)}")
    if kind == "dummy":
        return DummyPolicy(delay_s=delay_s)
    if path is None:
        raise ValueError(f"the {kind!r} policy is loaded from a folder: pass its path (--policy PATH)")
    if kind == "act":
        return LeRobotChunkPolicy(path)
    return served_vla(Path(path))


def served_vla(folder: Path) -> LeRobotChunkPolicy:
    """A course VLA through LeRobot's interface (policy type ``course_vla``), like every other served policy.

    An exported folder loads as it is; a run or model folder is exported first into a folder that lives
    only while the model loads (its weights stay where they are and are read once).
    """
    import tempfile

    from course_lib.vla.lerobot_policy.configuration_course_vla import vla_model_folder
    from course_lib.vla.lerobot_policy.export import export_lerobot_folder

    if vla_model_folder(folder) != folder:
        return LeRobotChunkPolicy(folder)
    with tempfile.TemporaryDirectory(prefix="course-vla-") as scratch:
        return LeRobotChunkPolicy(export_lerobot_folder(folder, Path(scratch) / "policy"))


def lerobot_features(input_features: dict[str, Any], any_image_size: bool = False) -> Features:
    """A LeRobot config's inputs as the server's features: images ``(3, H, W)`` become ``(H, W, 3)`` uint8
    (``(any, any, 3)`` with ``any_image_size``)."""
    features: Features = {}
    for key, feature in input_features.items():
        if key == "observation.state":
            features["state"] = {"dtype": "float32", "shape": list(feature.shape)}
        elif key.startswith("observation.images."):
            channels, height, width = feature.shape
            size = [ANY_SIZE, ANY_SIZE] if any_image_size else [height, width]
            camera = {"dtype": "uint8", "shape": [*size, channels]}
            if features.setdefault("front", camera) != camera:
                raise ValueError(f"the checkpoint's cameras have different sizes ({key}: {height}x{width}); the "
                                 "server sends one front frame to all of them: train with one size")
        else:
            raise ValueError(f"the checkpoint needs {key!r}, which the server cannot provide (only the joint "
                             "state and the front camera)")
    missing = sorted({"state", "front"} - features.keys())
    if missing:
        raise ValueError(f"the checkpoint does not use {' or '.join(missing)}; the server serves policies that see "
                         "the joint state and the front camera")
    return features


def _predicted_steps(policy: Any) -> int:
    """Steps per predicted chunk: Diffusion plans a horizon but hands out only ``n_action_steps`` of it; the
    course's VLA knows its own chunk (its LeRobot config holds no sizes)."""
    config = policy.config
    if config.type == "diffusion":
        return config.n_action_steps
    return getattr(policy, "chunk_size", None) or config.chunk_size


def features_of(observation: dict[str, np.ndarray]) -> Features:
    """What an observation provides, in the form of :attr:`ChunkPolicy.features` (to compare them)."""
    return {name: {"dtype": np.asarray(array).dtype.name, "shape": list(np.shape(array))}
            for name, array in observation.items()}


def format_shape(shape: list[int | None]) -> str:
    """``(96, 128, 3)``, ``(6,)``, ``(any, any, 3)``: as Python prints a shape, with ``any`` for a free size."""
    sizes = ["any" if size is ANY_SIZE else str(size) for size in shape]
    return f"({sizes[0]},)" if len(sizes) == 1 else f"({', '.join(sizes)})"


def describe_features(features: Features) -> str:
    """``state float32 (6,), front uint8 (96, 128, 3)``: for error messages."""
    return ", ".join(f"{name} {spec['dtype']} {format_shape(spec['shape'])}" for name, spec in features.items())


def shape_fits(shape: list[int | None], expected: list[int | None]) -> bool:
    return len(shape) == len(expected) and all(want is ANY_SIZE or got == want for got, want in zip(shape, expected))


def feature_differences(provided: Features, expected: Features) -> list[str]:
    """Every way ``provided`` differs from ``expected``, one sentence each (empty: they fit)."""
    problems = [f"{name!r} is missing" for name in expected if name not in provided]
    problems += [f"{name!r} is not used by the policy" for name in provided if name not in expected]
    for name in (name for name in expected if name in provided):
        got, want = provided[name], expected[name]
        if got["dtype"] != want["dtype"]:
            problems.append(f"{name!r} is {got['dtype']}, the policy expects {want['dtype']}")
        elif not shape_fits(got["shape"], want["shape"]):
            problems.append(f"{name!r} has shape {format_shape(got['shape'])}, the policy expects "
                            f"{format_shape(want['shape'])}{_shape_advice(want)}")
    return problems


def _shape_advice(spec: dict[str, Any]) -> str:
    if spec["dtype"] == "uint8" and len(spec["shape"]) == 3:
        return ": resize the camera frames or record/train at that size"
    return ""


def observation_problem(observation: dict[str, np.ndarray], features: Features) -> str | None:
    """Why ``observation`` does not fit ``features``, as one message for the client, or ``None``."""
    problems = feature_differences(features_of(observation), features)
    if not problems:
        return None
    return f"observation {'; '.join(problems)} (the policy expects {describe_features(features)})"


def observation_value_problem(observation: dict[str, np.ndarray]) -> str | None:
    """Why the values of ``observation`` (which fits the features) must not reach a model, or ``None``.

    NaN or infinity, which a model turns into NaN actions or, worse, into finite nonsense; and empty
    arrays, which a free size (``ANY_SIZE``) would let through.
    """
    problems = [problem for name, array in observation.items() if (problem := _value_problem(name, array))]
    return f"observation {'; '.join(problems)}" if problems else None


def _value_problem(name: str, array: np.ndarray) -> str | None:
    if array.size == 0:
        return f"{name!r} is empty (shape {format_shape(list(array.shape))}): send what the sensor read"
    if array.dtype.kind == "f":
        non_finite = int(array.size - np.count_nonzero(np.isfinite(array)))
        if non_finite:
            return (f"{name!r} holds {non_finite} NaN or infinite value{'s' if non_finite > 1 else ''}: check what "
                    "fills it (a servo that did not answer, a division by zero) before asking for actions")
    return None


def __getattr__(name: str):
    if name == "VLAChunkPolicy":  # ImportError: `from ... import` would replace an AttributeError's words
        raise ImportError("course_lib.deploy.policies.VLAChunkPolicy was removed: the VLA is served as LeRobot's "
                          "course_vla policy; use load_chunk_policy('vla', <run or model folder>)")
    raise AttributeError(f"module 'course_lib.deploy.policies' has no attribute {name!r}")
