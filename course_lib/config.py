"""One place for every setting the notebooks read.

A notebook never hard-codes a size. It asks ``load_config().sizes`` and gets the numbers for the
current scale, so the *same cells* run in seconds under CI (``smoke``), in minutes on a laptop
(``workshop``) or at the real sizes on a GPU (``full``). Settings come from environment variables so
that ``COURSE_SCALE=smoke make test`` and a teacher's shell both control them without editing code.

Environment variables
---------------------
``COURSE_SCALE``      ``smoke`` | ``workshop`` (default) | ``full``
``COURSE_HARDWARE``   ``1`` to drive a real SO-100 instead of the simulator (default ``0``)
``COURSE_ROBOT_PORT`` serial port of the follower arm on hardware, e.g. ``/dev/ttyACM1``
``COURSE_LEADER_PORT`` serial port of the leader arm you move by hand, e.g. ``/dev/ttyACM0``
``COURSE_CAMERA_TYPE`` cameras of the hardware path: ``opencv`` (default: USB cameras 0, 1, ...) or
                      ``so100_rig`` (the simulated rig's, ``python -m course_lib.sim.rig``)
``COURSE_WORKSPACE``  where datasets, checkpoints and logs go (default ``<repo>/workspace``)
``COURSE_SEED``       base random seed (default ``0``)
``HF_HUB_OFFLINE``    ``1`` never contacts the Hugging Face Hub. Importing ``course_lib`` sets it to ``1``
                      when it is unset, so ``jupyter lab`` behaves like ``make``; ``0`` uses the hub
``HF_LEROBOT_CALIBRATION`` where LeRobot keeps arm calibrations. On hardware the course leaves it to
                      you (unset: LeRobot's default, where ``lerobot-calibrate`` saves); the simulated
                      arm's files go to ``<workspace>/calibration`` so they never mix with a real arm's
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

Scale = Literal["smoke", "workshop", "full"]
SCALES: tuple[str, ...] = get_args(Scale)
CameraType = Literal["opencv", "so100_rig"]
CAMERA_TYPES: tuple[str, ...] = get_args(CameraType)


@dataclass(frozen=True)
class TrainSizes:
    """How long and how big one policy trains at a scale (``Sizes.train[policy]``)."""

    steps: int
    batch_size: int
    eval_every: int
    warmup_steps: int
    policy_options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Sizes:
    """The numbers that change with the scale. Code paths never do."""

    image_height: int
    """Camera frames rendered for the set-up notebook's previews."""
    image_width: int
    demo_seconds: float
    """How long the arm moves in the set-up notebook's simulation preview."""
    min_free_disk_gb: float
    """Free space the doctor asks for: datasets with video and checkpoints grow with the scale."""
    record_episodes: int
    """Demonstrations in the course dataset (fast recorder), half per cube colour."""
    single_task_episodes: int
    """Demonstrations in the red-cube dataset notebook 04 trains on. Measured at workshop scale: ACT from the
    camera reached 21/100 with 50 of them, 70/100 with 200 and 71/100 with 400, for the same 24 minutes of
    training. So no scale uses fewer than 200: with 50 the camera policy has not learned to find the cube.
    Those ran 15 actions of each 30-action chunk. Retrained on a newly recorded 200 (same settings, after
    the scene gained the parked cubes): 46/100 running 15, 74/100 running the whole chunk (the default now)."""
    record_height: int
    """Camera resolution of the course dataset: small on CPU, where training cost grows with pixels."""
    record_width: int
    lerobot_record_episodes: int
    """Episodes recorded through ``lerobot-record``, which runs in real time."""
    lerobot_record_episode_s: float
    """At least the expert leader's ``MIN_EPISODE_TIME_S`` (8 s), even at smoke scale: a shorter episode
    would cut its pick-and-place short."""
    sanity_steps: int
    """Steps of the quick training run that checks loss, gradients and data speed before the real one."""
    eval_episodes: int
    """Simulated episodes a trained policy is evaluated on in the notebooks (benchmarks use 100)."""
    train: dict[str, TrainSizes]
    """Training run and model size per policy type (``"act"``, ``"diffusion"``)."""


DATA_DIR = Path(__file__).resolve().parent.parent / "data"
"""The checkout's ``data/`` folder of small shipped assets (the course is installed editable)."""

TINY_SMOLVLA: dict[str, Any] = {
    "vlm_model_name": str(DATA_DIR / "smolvlm_tiny"),
    "load_vlm_weights": False, "num_vlm_layers": -1, "resize_imgs_with_padding": (128, 128),
    "freeze_vision_encoder": False, "train_expert_only": False,
}
"""SmolVLA on the course's tiny SmolVLM (``course_lib.smolvla.backbone``), all of it trained: the VLM's
weights start random here, and a frozen random encoder is a fixed random feature extractor."""

SIZES: dict[str, Sizes] = {
    "smoke": Sizes(
        image_height=96, image_width=128, demo_seconds=1.0, min_free_disk_gb=2,
        record_episodes=4, single_task_episodes=4, record_height=96, record_width=128,
        lerobot_record_episodes=1, lerobot_record_episode_s=8.0,
        sanity_steps=3, eval_episodes=1,
        # Seconds on a CPU: proves the pipeline runs, learns nothing.
        train={
            "act": TrainSizes(steps=4, batch_size=2, eval_every=2, warmup_steps=1, policy_options={
                "dim_model": 32, "dim_feedforward": 64, "n_heads": 2, "n_encoder_layers": 1,
                "use_vae": False, "chunk_size": 10, "n_action_steps": 10}),
            "diffusion": TrainSizes(steps=4, batch_size=2, eval_every=2, warmup_steps=1, policy_options={
                "down_dims": (16, 32), "diffusion_step_embed_dim": 16, "n_groups": 4, "horizon": 8,
                "n_action_steps": 4, "num_inference_steps": 2, "crop_shape": None}),
            "smolvla": TrainSizes(steps=4, batch_size=2, eval_every=2, warmup_steps=1, policy_options={
                **TINY_SMOLVLA, "chunk_size": 10, "n_action_steps": 10, "num_steps": 2}),
        }),
    "workshop": Sizes(
        image_height=240, image_width=320, demo_seconds=10.0, min_free_disk_gb=10,
        record_episodes=50, single_task_episodes=200, record_height=96, record_width=128,
        lerobot_record_episodes=2, lerobot_record_episode_s=10.0,
        sanity_steps=100, eval_episodes=10,
        # A 2-core laptop CPU, 2 threads: ACT on the front camera (96×128) + joint state runs ≈ 1 step/s
        # (2600 steps ≈ 45 min); state-only inputs (PRIVILEGED_FEATURES) ≈ 3.6 steps/s at batch 32.
        train={
            "act": TrainSizes(steps=2600, batch_size=16, eval_every=250, warmup_steps=100, policy_options={
                "dim_model": 128, "dim_feedforward": 512, "n_heads": 4, "n_encoder_layers": 2,
                # LeRobot's own chunk of 100 actions (3.3 s), all of them run before the next prediction,
                # and no VAE (a scripted expert shows one way per scene). Measured on the camera policy,
                # 100 seeded scenes: 82/100 against 74/100 for chunks of 30 with the VAE (3000 steps);
                # running 15 of 30, 46/100; running 5 or 1, 0/30 (it hesitates over the cube). Each
                # prediction from one frame must guess how far a move has got: fewer guesses, fewer misses.
                "use_vae": False, "chunk_size": 100, "n_action_steps": 100}),
            "diffusion": TrainSizes(steps=1500, batch_size=16, eval_every=250, warmup_steps=100, policy_options={
                "down_dims": (64, 128, 256), "diffusion_step_embed_dim": 64, "crop_shape": (84, 112),
                "num_inference_steps": 10, "noise_scheduler_type": "DDIM"}),
            "smolvla": TrainSizes(steps=6000, batch_size=32, eval_every=500, warmup_steps=200, policy_options={
                **TINY_SMOLVLA, "chunk_size": 30, "n_action_steps": 15}),
        }),
    "full": Sizes(
        image_height=480, image_width=640, demo_seconds=10.0, min_free_disk_gb=50,
        record_episodes=50, single_task_episodes=200, record_height=480, record_width=640,
        lerobot_record_episodes=2, lerobot_record_episode_s=10.0,
        sanity_steps=200, eval_episodes=100,
        # LeRobot's standard model sizes, for a GPU.
        train={
            "act": TrainSizes(steps=100_000, batch_size=8, eval_every=5000, warmup_steps=1000),
            "diffusion": TrainSizes(steps=200_000, batch_size=64, eval_every=10_000, warmup_steps=500),
            # LeRobot's SmolVLA fine-tuning recipe (batch 64, 20k steps) on the course's backbone.
            "smolvla": TrainSizes(steps=20_000, batch_size=64, eval_every=2000, warmup_steps=1000,
                                  policy_options=TINY_SMOLVLA),
        }),
}


def default_hub_offline() -> None:
    """Set ``HF_HUB_OFFLINE=1`` when it is unset: the course's default, also under ``jupyter lab``.

    The course never needs the Hugging Face Hub, and without a route to it every lookup retries
    for about 25 s before failing. ``huggingface_hub`` reads the variable once, when it is first
    imported, so ``course_lib/__init__.py`` calls this before any module imports it. A value the
    learner set (``0`` to use the hub) is kept.
    """
    if not os.environ.get("HF_HUB_OFFLINE"):
        os.environ["HF_HUB_OFFLINE"] = "1"



def _repo_root() -> Path | None:
    """The checkout this package lives in, when installed in editable mode (the course default)."""
    candidate = Path(__file__).resolve().parent.parent
    return candidate if (candidate / "pyproject.toml").is_file() else None


def default_workspace() -> Path:
    """``<repo>/workspace`` for a checkout (gitignored), else a folder in the home directory."""
    root = _repo_root()
    return root / "workspace" if root else Path.home() / "so100-course-workspace"


def _env_flag(name: str, default: bool) -> bool:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    if value.lower() in {"1", "true", "yes", "on"}:
        return True
    if value.lower() in {"0", "false", "no", "off"}:
        return False
    raise ValueError(f"{name}={value!r} is not a yes/no value: use 1 or 0.")


@dataclass(frozen=True)
class CourseConfig:
    """The settings of one course run; build it with :func:`load_config`."""

    scale: Scale = "workshop"
    hardware: bool = False
    robot_port: str | None = None
    leader_port: str | None = None
    camera_type: CameraType = "opencv"
    workspace: Path = field(default_factory=default_workspace)
    seed: int = 0
    hub_offline: bool = True

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ValueError(
                f"Unknown course scale {self.scale!r}. Choose one of {', '.join(SCALES)} "
                f"(e.g. export COURSE_SCALE=smoke)."
            )
        if self.camera_type not in CAMERA_TYPES:
            raise ValueError(f"Unknown COURSE_CAMERA_TYPE {self.camera_type!r}: use {' or '.join(CAMERA_TYPES)}.")
        if self.hardware and not self.robot_port:
            raise ValueError(
                "COURSE_HARDWARE=1 needs the follower arm's serial port: set COURSE_ROBOT_PORT "
                "(find it with `lerobot-find-port`), or set COURSE_HARDWARE=0 to use the simulator."
            )

    @property
    def sizes(self) -> Sizes:
        return SIZES[self.scale]

    @property
    def datasets_dir(self) -> Path:
        return self.workspace / "datasets"

    @property
    def checkpoints_dir(self) -> Path:
        return self.workspace / "checkpoints"

    @property
    def logs_dir(self) -> Path:
        return self.workspace / "logs"

    def lerobot_cli_environment(self) -> dict[str, str]:
        """Environment variables LeRobot's commands need on top of the learner's own.

        The simulated arm keeps its calibration files in the workspace, so a simulated run never
        writes into the folder of a real arm. On hardware nothing is set: the calibration that
        ``lerobot-calibrate`` saved (in LeRobot's default folder, or in ``HF_LEROBOT_CALIBRATION``
        if the learner set it) must be the one ``lerobot-record`` finds.
        """
        if self.hardware:
            return {}
        return {"HF_LEROBOT_CALIBRATION": str(self.workspace / "calibration")}

    def ensure_workspace(self) -> Path:
        """Create the workspace folders; fail early, with the fix, if the disk refuses."""
        for folder in (self.datasets_dir, self.checkpoints_dir, self.logs_dir):
            check_writable(folder)
        return self.workspace


def check_writable(folder: Path) -> None:
    """Create ``folder`` and write a file in it, so a read-only or full disk fails before any work."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise PermissionError(
            f"cannot write to {folder} ({error.strerror}). Point COURSE_WORKSPACE at a folder you can "
            f"write to, with a few GB free."
        ) from error


def load_config() -> CourseConfig:
    """Read the course settings from the environment (see the module docstring)."""
    workspace = os.environ.get("COURSE_WORKSPACE")
    return CourseConfig(
        scale=os.environ.get("COURSE_SCALE", "workshop") or "workshop",  # type: ignore[arg-type]
        hardware=_env_flag("COURSE_HARDWARE", False),
        robot_port=os.environ.get("COURSE_ROBOT_PORT") or None,
        leader_port=os.environ.get("COURSE_LEADER_PORT") or None,
        camera_type=os.environ.get("COURSE_CAMERA_TYPE") or "opencv",  # type: ignore[arg-type]
        workspace=Path(workspace).expanduser() if workspace else default_workspace(),
        seed=int(os.environ.get("COURSE_SEED", "0")),
        hub_offline=_env_flag("HF_HUB_OFFLINE", True),
    )
