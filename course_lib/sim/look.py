"""How the scene looks, apart from where things lie: the lighting, the front camera's pose, the paint.

A camera policy trained under one light, from one camera pose, on one shade of red has never seen
anything else. :class:`Look` changes those and only those (the physics stays the same), so the
``visual`` evaluation suite can ask how much of a small change the policy survives. A real arm's
camera is bumped and a room's light changes during a workshop; this is the simulated version.
:mod:`course_lib.sim.randomize` draws a different look for every recorded episode (domain randomization).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

CAMERA = "front"
KEY_LIGHT = "key"
TABLE, BIN = "table_top", "bin"
"""The materials :attr:`Look.table_rgb_shift` and :attr:`Look.bin_rgb_shift` repaint."""
MAX_LIGHT_ELEVATION_DEG = 60.0
"""The key light shines 70.5 degrees below the horizon: tilted by at most this, it still shines down on the table."""


@dataclass(frozen=True)
class Look:
    """A change of appearance; the default is the scene every dataset was recorded in."""

    light: float = 1.0
    """Brightness: the key light and the headlight scaled by this factor."""
    light_azimuth_deg: float = 0.0
    """Degrees the key light's direction turns about the vertical (positive: anticlockwise seen from above)."""
    light_elevation_deg: float = 0.0
    """Degrees the key light's direction tilts about its own horizontal axis (positive: towards the horizon)."""
    camera_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Metres the front camera moves (world frame: x forward, y left, z up)."""
    camera_pitch_deg: float = 0.0
    """Degrees the front camera turns about its own horizontal axis (positive: looks further up)."""
    cube_rgb: tuple[float, float, float] | None = None
    """The task's cube repainted (red, green, blue in 0..1); ``None`` keeps its colour."""
    cube_shade: float = 1.0
    """The task's cube (its own colour, or ``cube_rgb``) made darker (< 1) or lighter (> 1) by this factor."""
    table_rgb_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Added to the table top's red, green and blue (each result kept in 0..1)."""
    bin_rgb_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Added to the bin's red, green and blue (each result kept in 0..1)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.light <= 3.0:
            raise ValueError(f"light must be a brightness factor in (0, 3], got {self.light}")
        if abs(self.light_elevation_deg) > MAX_LIGHT_ELEVATION_DEG:
            raise ValueError(f"light_elevation_deg must be within ±{MAX_LIGHT_ELEVATION_DEG:g} (the key light must "
                             f"still shine down on the table), got {self.light_elevation_deg}")
        if self.cube_rgb is not None and not all(0.0 <= value <= 1.0 for value in self.cube_rgb):
            raise ValueError(f"cube_rgb must be three values in 0..1, got {self.cube_rgb}")
        if not 0.0 < self.cube_shade <= 3.0:
            raise ValueError(f"cube_shade must be a brightness factor in (0, 3], got {self.cube_shade}")
        for name in ("table_rgb_shift", "bin_rgb_shift"):
            if not all(-1.0 <= value <= 1.0 for value in getattr(self, name)):
                raise ValueError(f"{name} must be three values in -1..1, got {getattr(self, name)}")


class Appearance:
    """Applies a :class:`Look` to a MuJoCo model, always starting from the model's own values."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._light = model.light(KEY_LIGHT).id
        self._camera = model.camera(CAMERA).id
        self._table, self._bin = model.material(TABLE).id, model.material(BIN).id
        self._nominal = {
            "light_diffuse": model.light_diffuse[self._light].copy(),
            "light_dir": model.light_dir[self._light].copy(),
            "headlight_ambient": model.vis.headlight.ambient.copy(),
            "headlight_diffuse": model.vis.headlight.diffuse.copy(),
            "cam_pos": model.cam_pos[self._camera].copy(),
            "cam_quat": model.cam_quat[self._camera].copy(),
            "mat_rgba": model.mat_rgba.copy(),
        }

    def apply(self, look: Look, cube_color: str) -> None:
        nominal, model = self._nominal, self.model
        model.light_diffuse[self._light] = nominal["light_diffuse"] * look.light
        model.light_dir[self._light] = turned(nominal["light_dir"], look.light_azimuth_deg, look.light_elevation_deg)
        model.vis.headlight.ambient = nominal["headlight_ambient"] * look.light
        model.vis.headlight.diffuse = nominal["headlight_diffuse"] * look.light
        model.cam_pos[self._camera] = nominal["cam_pos"] + np.asarray(look.camera_shift)
        model.cam_quat[self._camera] = pitched(nominal["cam_quat"], look.camera_pitch_deg)
        self._paint(look, model.material(f"{cube_color}_cube").id)

    def _paint(self, look: Look, cube: int) -> None:
        """Every material back to the model's own colour, then the table, the bin and the task's cube changed."""
        self.model.mat_rgba[:] = self._nominal["mat_rgba"]
        rgb = self.model.mat_rgba[:, :3]  # a view: writing it repaints the model
        rgb[self._table] = np.clip(rgb[self._table] + look.table_rgb_shift, 0.0, 1.0)
        rgb[self._bin] = np.clip(rgb[self._bin] + look.bin_rgb_shift, 0.0, 1.0)
        if look.cube_rgb is not None:
            rgb[cube] = look.cube_rgb
        rgb[cube] = np.clip(rgb[cube] * look.cube_shade, 0.0, 1.0)


def turned(direction: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """``direction`` tilted ``elevation_deg`` towards the horizon, then turned ``azimuth_deg`` about the vertical."""
    horizontal_axis = np.cross(direction, [0.0, 0.0, 1.0])
    tilted = rotated(np.asarray(direction, dtype=float), horizontal_axis, elevation_deg)
    return rotated(tilted, np.array([0.0, 0.0, 1.0]), azimuth_deg)


def rotated(vector: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """``vector`` turned by ``degrees`` about ``axis`` (right-hand rule)."""
    turn, result = np.zeros(4), np.zeros(3)
    mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis), np.deg2rad(degrees))
    mujoco.mju_rotVecQuat(result, vector, turn)
    return result


def pitched(quaternion: np.ndarray, degrees: float) -> np.ndarray:
    """``quaternion`` turned by ``degrees`` about its own x axis (a MuJoCo camera's horizontal axis)."""
    half = np.deg2rad(degrees) / 2
    turn = np.array([np.cos(half), np.sin(half), 0.0, 0.0])
    result = np.zeros(4)
    mujoco.mju_mulQuat(result, np.asarray(quaternion, dtype=float), turn)
    return result
