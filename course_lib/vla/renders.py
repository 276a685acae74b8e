"""The VLM stage's data: unlimited labelled renders of the simulated table, with exact answers.

A real VLA starts from a vision-language model that saw millions of captioned web images before any robot
data; that is where it learnt to find a green cube. The course has no web, so the simulator plays it: every
scene here is a fresh random layout -- one to three cubes of all five colours (green too: a VLM knows green
although no robot demonstration picked it), the arm at a random pose with the jaws open or shut, now and then
a cube already in the bin, and the light and front camera moved a little, drawn by the recorder's own
randomizer (:func:`course_lib.sim.randomize.draw_look`; :data:`VLM_STAGE_LOOKS` by default). The
simulator knows every answer exactly, so the questions of :mod:`course_lib.vla.questions` cost nothing to
label.

Renders are made in shards of ``SHARD_SIZE`` scenes, each fully determined by its first seed, and cached as
``.npz`` files, so a second run (or a resumed one) reads instead of rendering. A training run takes as many
shards as its length needs: the model sees tens of thousands of scenes, never a fixed few hundred. Scenes for
measuring come from ``FRESH_SEED`` on, a range no training shard uses.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from course_lib.sim.randomize import Randomization, draw_look
from course_lib.sim.scene import CUBE_COLORS, HOME_POSE, SO100Sim
from course_lib.sim.units import GRIPPER_INDEX

SHARD_SIZE = 1000
FRESH_SEED = 4_000_000
"""First seed of the scenes localisation is measured on: far above every demonstration's and evaluation's seeds."""
MAX_FRESH_SCENES = 1_000_000
TRAIN_SEED = FRESH_SEED + MAX_FRESH_SCENES
"""First seed of the training shards, which only count upwards from here: never a measuring scene."""
RENDER_VERSION = "1"
"""Part of a shard's file name: bumped when what a seed renders changes, so no stale shard is reused."""
OPEN_GRIPPER = (20.0, 100.0)
"""Jaw openings (LeRobot 0-100) drawn for an open gripper; a shut one is drawn from ``SHUT_GRIPPER``: the gap
between them keeps "is the gripper open?" unambiguous."""
SHUT_GRIPPER = (0.0, 5.0)
VLM_STAGE_LOOKS = Randomization(light=(0.6, 1.5), light_azimuth_deg=0.0, light_elevation_deg=0.0, camera_shift_m=0.02,
                                camera_tilt_deg=3.0, table_rgb=0.0, bin_rgb=0.0, cube_shade=(1.0, 1.0))
"""The looks the shipped VLM stage was rendered under: the visual suite's light (x0.6 .. x1.5) and camera changes
(2 cm, 3 degrees) at the ends of the ranges. ``RenderSettings(looks=Randomization())`` renders the recorder's wider
default ranges instead (light direction, table, bin and cube shade too)."""


@dataclass(frozen=True)
class RenderSettings:
    """What varies from scene to scene, and by how much."""

    height: int = 96
    width: int = 128
    """The recorded datasets' frame size: the model's resize sees the same pixels in both."""
    max_cubes: int = 3
    in_bin_rate: float = 0.2
    """Share of scenes with one cube already lying in the bin."""
    home_pose_rate: float = 0.3
    """Share of scenes with the arm near its start pose, where every episode's first frames are."""
    looks: Randomization = VLM_STAGE_LOOKS
    """How far the light, the front camera and the paint vary from scene to scene."""

    def cache_key(self) -> str:
        """A short fingerprint of every setting: shards rendered under other settings are never reused."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:10]


@dataclass
class Renders:
    """Scenes and their labels as flat arrays of length ``N``; colour ``c`` is column ``CUBE_COLORS.index(c)``."""

    images: np.ndarray
    """(N, H, W, 3) uint8 front-camera frames."""
    cube_xy: np.ndarray
    """(N, 5, 2) float32 table position of each colour's cube (metres); NaN when that cube is not in the scene."""
    in_bin: np.ndarray
    """(N, 5) bool: the cube lies in the bin."""
    gripper_xyz: np.ndarray
    """(N, 3) float32 position of the grasp point between the jaws (metres)."""
    gripper_open: np.ndarray
    """(N,) bool."""

    def __len__(self) -> int:
        return len(self.images)

    @property
    def on_table(self) -> np.ndarray:
        """(N, 5) bool: the cube is in the scene and not in the bin."""
        return np.isfinite(self.cube_xy[..., 0]) & ~self.in_bin


def random_arm_pose(rng: np.random.Generator, ik, settings: RenderSettings) -> np.ndarray:
    """Joint values (LeRobot units) that put the jaws somewhere a task could: near home, or over the table.

    Over the table the pose comes from the expert's inverse kinematics with the jaws pointing down, as in a
    demonstration; the jaw opening is open or shut (never in between).
    """
    from course_lib.sim.expert import top_down_rotation
    from course_lib.sim.units import sim_to_lerobot

    if rng.random() < settings.home_pose_rate:
        pose = HOME_POSE + rng.normal(0.0, 5.0, size=len(HOME_POSE))
    else:
        radius, azimuth = rng.uniform(0.08, 0.26), rng.uniform(np.deg2rad(-60), np.deg2rad(90))
        target = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), rng.uniform(0.02, 0.15)])
        q_home = np.deg2rad(HOME_POSE[:GRIPPER_INDEX])
        q_arm = ik.solve(target, top_down_rotation(azimuth + rng.uniform(-0.8, 0.8)), q_home)
        pose = sim_to_lerobot(np.r_[q_arm, 0.0])
    pose[GRIPPER_INDEX] = rng.uniform(*(OPEN_GRIPPER if rng.random() < 0.5 else SHUT_GRIPPER))
    return pose


def render_scene(sim: SO100Sim, ik, seed: int, settings: RenderSettings) -> dict[str, np.ndarray]:
    """One random scene, rendered, with its labels (the arrays of one row of :class:`Renders`)."""
    rng = np.random.default_rng([seed, 7])
    n_cubes = int(rng.integers(1, settings.max_cubes + 1))
    cubes = tuple(rng.choice(CUBE_COLORS, size=n_cubes, replace=False).tolist())
    sim.reset(seed, cube_color=cubes[0], cubes=cubes, look=draw_look(rng, settings.looks))
    in_bin = np.zeros(len(CUBE_COLORS), dtype=bool)
    if rng.random() < settings.in_bin_rate:
        binned = cubes[int(rng.integers(n_cubes))]
        sim.put_in_bin(binned, rng.uniform(-0.02, 0.02, size=2))
        in_bin[CUBE_COLORS.index(binned)] = True
    pose = random_arm_pose(rng, ik, settings)
    sim.set_arm_pose(pose)
    cube_xy = np.full((len(CUBE_COLORS), 2), np.nan, dtype=np.float32)
    for colour in cubes:
        cube_xy[CUBE_COLORS.index(colour)] = sim.cube_pose(colour)[:2]
    return {"images": sim.render("front", settings.height, settings.width), "cube_xy": cube_xy, "in_bin": in_bin,
            "gripper_xyz": sim.grasp_position().astype(np.float32),
            "gripper_open": np.bool_(pose[GRIPPER_INDEX] >= OPEN_GRIPPER[0])}


def render_scenes(first_seed: int, n: int, settings: RenderSettings = RenderSettings(),
                  progress: bool = False) -> Renders:
    """``n`` scenes from seeds ``first_seed ...``: the same seeds always give the same scenes."""
    from tqdm.auto import tqdm

    from course_lib.sim.expert import ArmIK

    sim = SO100Sim()
    ik = ArmIK(sim.model)
    rows = [render_scene(sim, ik, seed, settings)
            for seed in tqdm(range(first_seed, first_seed + n), desc="render scenes", disable=not progress)]
    sim.close()
    return Renders(**{name: np.stack([row[name] for row in rows]) for name in rows[0]})


def shard_path(cache_dir: Path, first_seed: int, settings: RenderSettings) -> Path:
    return Path(cache_dir) / (f"renders-v{RENDER_VERSION}-{settings.height}x{settings.width}-{settings.cache_key()}"
                              f"-{first_seed}-{SHARD_SIZE}.npz")


def load_shard(cache_dir: Path, index: int, settings: RenderSettings = RenderSettings(),
               progress: bool = False) -> Renders:
    """Training shard ``index`` (scenes ``TRAIN_SEED + index * SHARD_SIZE ...``), rendered once and cached."""
    first_seed = TRAIN_SEED + index * SHARD_SIZE
    path = shard_path(cache_dir, first_seed, settings)
    if path.is_file():
        with np.load(path) as saved:
            return Renders(**{name: saved[name] for name in saved.files})
    renders = render_scenes(first_seed, SHARD_SIZE, settings, progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npz")
    np.savez(partial, **vars(renders))
    partial.replace(path)  # a killed render leaves no half shard behind
    return renders


def fresh_scenes(n: int, settings: RenderSettings = RenderSettings()) -> Renders:
    """``n`` scenes no training shard contains: where localisation on *unseen* scenes is measured."""
    if not 0 < n <= MAX_FRESH_SCENES:
        raise ValueError(f"fresh_scenes renders 1 to {MAX_FRESH_SCENES:,} scenes, got {n}.")
    return render_scenes(FRESH_SEED, n, settings)

