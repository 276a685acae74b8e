"""Domain randomization: a different look for every recorded episode, drawn from stated ranges.

A camera policy trained in one room learns that room: it scored 85/100 on the standard scenes and 0/17 with
the light dimmed or the front camera moved 2 cm. The remedy is in the data: record each demonstration under
its own light, camera pose and paint (:class:`Randomization` says how much each may vary), so that the
policy cannot lean on any one of them. :func:`look_for_episode` turns a scene seed into that episode's
:class:`~course_lib.sim.look.Look`, from a random stream of its own, so randomizing a recording leaves
every layout and every expert motion exactly as in the plain recording: only the pixels differ.

**Interpolation against extrapolation.** A network is reliable between the examples it was trained on and
unreliable beyond them. :func:`inside` tells which looks lie within a randomization's ranges. The default
ranges contain every appearance change of the ``visual`` evaluation suite (light ×0.6 and ×1.5, the camera
moved 2 cm or tilted 3°, the cube repainted darker), with a margin, so on that suite a randomized policy
*interpolates*; the ``visual_far`` suite (:data:`course_lib.scenes.VISUAL_FAR_VARIANTS`) makes the same kinds
of change about twice as far, where it must *extrapolate*. The suite's third cube is not a change of appearance: no range here covers it. (A narrower
randomization, e.g. ``Randomization(light=(0.8, 1.25), camera_shift_m=0.01, camera_tilt_deg=1.5,
cube_shade=(0.85, 1.15))``, makes the visual suite itself extrapolation.)

Image augmentation (LeRobot's ``image_transforms``) jitters the recorded pixels' brightness, contrast and
framing; it cannot show the scene from another camera pose or under light from another direction, which
randomizing the scene does. On a real arm the lesson is the same: vary the light and nudge the camera
between demonstrations, over the range the robot will meet.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cache

import mujoco
import numpy as np

from course_lib.sim.look import MAX_LIGHT_ELEVATION_DEG, Look
from course_lib.sim.scene import MODEL_PATH, SO100Sim, check_color

LOOK_STREAM = 2
"""An episode's look comes from ``np.random.default_rng([scene_seed, LOOK_STREAM])``: a stream of its own,
so the scene's layout (``default_rng(scene_seed)``) and its distractor (``[scene_seed, 1]``) draw as always."""
SHADE_TOLERANCE = 0.03
"""A repaint counts as a shade of the cube's own colour when one factor reproduces it to within this, per
channel (8/255): the visual suite's dark red (0.55, 0.05, 0.05) is 0.64 × red (0.85, 0.1, 0.1) to within 0.015."""
LIMITS = {"light_azimuth_deg": 180.0, "light_elevation_deg": MAX_LIGHT_ELEVATION_DEG, "camera_shift_m": 0.1,
          "camera_tilt_deg": 20.0, "table_rgb": 0.5, "bin_rgb": 0.5}
"""The largest half-width each ± range may have: a 10 cm shift or a 20° tilt already loses part of the table."""
FACTOR_LIMIT = 3.0
"""Brightness factors (``light``, ``cube_shade``) lie in (0, 3], as :class:`Look` accepts them."""


@dataclass(frozen=True)
class Randomization:
    """How far each episode's look may stray from the recorded scene: uniform draws within these ranges.

    The defaults contain the ``visual`` suite's changes with a margin (see the module docstring).
    """

    light: tuple[float, float] = (0.5, 1.7)
    """Brightness factor range (the visual suite dims to 0.6 and brightens to 1.5)."""
    light_azimuth_deg: float = 45.0
    """The key light turns up to ± this about the vertical."""
    light_elevation_deg: float = 15.0
    """And tilts up to ± this towards or away from the horizon."""
    camera_shift_m: float = 0.03
    """The front camera moves up to ± this along each axis (the visual suite moves it 2 cm)."""
    camera_tilt_deg: float = 5.0
    """And pitches up to ± this (the visual suite tilts it 3°)."""
    table_rgb: float = 0.08
    """Each of the table top's red, green and blue moves up to ± this (0..1 scale)."""
    bin_rgb: float = 0.08
    """The same for the bin."""
    cube_shade: tuple[float, float] = (0.6, 1.15)
    """Brightness factor range of the task's cube (the visual suite's dark red is 0.64 × red)."""

    def __post_init__(self) -> None:
        for name in ("light", "cube_shade"):
            check_factor_range(name, getattr(self, name))
        for name, limit in LIMITS.items():
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= value <= limit:
                raise ValueError(f"Randomization.{name} is a half-width in [0, {limit:g}] (the look varies by ± it), "
                                 f"got {value!r}; use e.g. {getattr(Randomization, name)!r}, or 0 to keep it fixed")

    @classmethod
    def off(cls) -> Randomization:
        """No range at all: every episode looks exactly as recorded (the same as no randomization)."""
        return cls(light=(1.0, 1.0), cube_shade=(1.0, 1.0), **dict.fromkeys(LIMITS, 0.0))

    def to_json(self) -> dict:
        """The ranges as plain JSON values, for the note a randomized dataset keeps of them."""
        return {field.name: getattr(self, field.name) for field in fields(self)}

    @classmethod
    def from_json(cls, values: dict) -> Randomization:
        """Read back :meth:`to_json` (JSON turns the ranges' tuples into lists)."""
        return cls(**{name: tuple(value) if isinstance(value, list) else value for name, value in values.items()})


def check_factor_range(name: str, value) -> None:
    """Refuse a brightness range that is not ``(low, high)`` with ``0 < low <= high <= 3``."""
    valid = (isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value)
             and 0.0 < value[0] <= value[1] <= FACTOR_LIMIT)
    if not valid:
        raise ValueError(f"Randomization.{name} is a (low, high) brightness factor range with 0 < low <= high <= "
                         f"{FACTOR_LIMIT:g}, got {value!r}; use e.g. {getattr(Randomization, name)!r}, or (1.0, 1.0) "
                         "to keep it fixed")


def look_for_episode(seed: int, randomization: Randomization | None) -> Look:
    """The look of the episode whose scene is laid out by ``seed``: the same seed, the same look.

    ``None`` (no randomization) gives the recorded scene's look, ``Look()``.
    """
    if randomization is None:
        return Look()
    return draw_look(np.random.default_rng([seed, LOOK_STREAM]), randomization)


def draw_look(rng: np.random.Generator, randomization: Randomization) -> Look:
    """One look within ``randomization``'s ranges, drawn from ``rng``.

    The recorder draws from a stream of the episode's own (:func:`look_for_episode`); the VLM stage's renders
    (:mod:`course_lib.vla.renders`) from their scene's stream. A range of zero width is a fixed value and
    draws nothing, so narrower settings leave every later draw of the same stream as it was.
    """
    r = randomization

    def between(low: float, high: float, size: int | None = None):
        if low == high:
            return low if size is None else np.full(size, low)
        return rng.uniform(low, high, size)

    camera_shift = between(-r.camera_shift_m, r.camera_shift_m, 3)
    light = between(*r.light)
    camera_pitch = between(-r.camera_tilt_deg, r.camera_tilt_deg)
    return Look(light=float(light), camera_shift=tuple(camera_shift.tolist()), camera_pitch_deg=float(camera_pitch),
                light_azimuth_deg=float(between(-r.light_azimuth_deg, r.light_azimuth_deg)),
                light_elevation_deg=float(between(-r.light_elevation_deg, r.light_elevation_deg)),
                table_rgb_shift=tuple(between(-r.table_rgb, r.table_rgb, 3).tolist()),
                bin_rgb_shift=tuple(between(-r.bin_rgb, r.bin_rgb, 3).tolist()),
                cube_shade=float(between(*r.cube_shade)))


def preview_looks(seeds: list[int], randomization: Randomization | None = None, cube_color: str = "red",
                  size: tuple[int, int] = (192, 256)) -> tuple[list[np.ndarray], list[str]]:
    """The front camera's view of each scene seed under the look a randomized recording gives it, with captions.

    What a learner should look at before recording: if the policy's camera could never see the cube under some
    of these looks, the ranges are too wide; if they all look alike, too narrow.
    """
    randomization = randomization or Randomization()
    sim, frames, captions = SO100Sim(), [], []
    try:
        for seed in seeds:
            look = look_for_episode(seed, randomization)
            sim.reset(seed, cube_color=cube_color, look=look)
            frames.append(sim.render("front", *size))
            captions.append(f"scene {seed}: light x{look.light:.2f}\ncamera moved "
                            f"{100 * max(map(abs, look.camera_shift)):.1f} cm, tilted {look.camera_pitch_deg:+.1f} deg")
    finally:
        sim.close()
    return frames, captions


def inside(randomization: Randomization | None, look: Look, cube_color: str = "red") -> bool:
    """Whether ``look`` is one :func:`look_for_episode` could draw: every change within its range.

    ``cube_color`` is the task's cube, whose own colour a repaint (``look.cube_rgb``) is compared with.
    """
    r = randomization or Randomization.off()
    shade = cube_shade_of(look, cube_color)
    return (r.light[0] <= look.light <= r.light[1] and abs(look.light_azimuth_deg) <= r.light_azimuth_deg
            and abs(look.light_elevation_deg) <= r.light_elevation_deg
            and max(map(abs, look.camera_shift)) <= r.camera_shift_m and abs(look.camera_pitch_deg) <= r.camera_tilt_deg
            and max(map(abs, look.table_rgb_shift)) <= r.table_rgb and max(map(abs, look.bin_rgb_shift)) <= r.bin_rgb
            and shade is not None and r.cube_shade[0] <= shade <= r.cube_shade[1])


def cube_shade_of(look: Look, cube_color: str) -> float | None:
    """The brightness factor that gives the task's cube its colour in ``look``; None when repainted another colour."""
    if look.cube_rgb is None:
        return look.cube_shade
    own, repaint = cube_paint(cube_color), np.asarray(look.cube_rgb)
    factor = float(repaint @ own / (own @ own))  # the closest shade of its own colour
    return factor * look.cube_shade if np.abs(repaint - factor * own).max() <= SHADE_TOLERANCE else None


@cache
def cube_paint(cube_color: str) -> np.ndarray:
    """A cube's own red, green and blue, as the scene file paints it."""
    check_color(cube_color)
    model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    return model.mat_rgba[model.material(f"{cube_color}_cube").id, :3].astype(float)
