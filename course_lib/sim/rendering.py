"""Headless OpenGL rendering for the simulator.

MuJoCo picks its OpenGL backend from the ``MUJOCO_GL`` environment variable when ``mujoco`` is
first imported; ``course_lib/sim/__init__.py`` sets the default (``egl``) before that happens. On
a machine without a display, ``egl`` (Mesa's software rasteriser llvmpipe, or a GPU driver) is
the usual choice; ``osmesa`` is a slower fallback.
"""

import os

import mujoco
import numpy as np

DEFAULT_GL_BACKEND = "egl"

# The Debian/Ubuntu packages that provide each backend's libraries.
GL_PACKAGES = {
    "egl": "libegl1 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
    "glfw": "libglfw3 (and a display)",
}


def _install_hint(backend: str) -> str:
    packages = GL_PACKAGES.get(backend, GL_PACKAGES[DEFAULT_GL_BACKEND])
    return (
        f"MuJoCo could not render with MUJOCO_GL={backend!r}. Install the system libraries "
        f"(Debian/Ubuntu: `sudo apt-get install {packages}`), or set MUJOCO_GL=osmesa "
        f"(package libosmesa6) or MUJOCO_GL=egl (packages libegl1 libgl1-mesa-dri) before "
        f"starting Python."
    )


def check_renderer() -> None:
    """Render one tiny frame; raise ``RuntimeError`` with an install hint if that fails."""
    backend = os.environ.get("MUJOCO_GL", DEFAULT_GL_BACKEND)
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><geom type='box' size='.1 .1 .1'/></worldbody></mujoco>"
    )
    try:
        with mujoco.Renderer(model, height=8, width=8) as renderer:
            renderer.update_scene(mujoco.MjData(model))
            frame = renderer.render()
    except Exception as error:  # MuJoCo raises several types depending on the backend.
        raise RuntimeError(_install_hint(backend)) from error
    if frame.shape != (8, 8, 3):
        raise RuntimeError(_install_hint(backend))


class RendererCache:
    """One ``mujoco.Renderer`` per image size, shared by every camera of that size.

    Creating a renderer allocates an OpenGL context and framebuffers (tens of milliseconds), so
    renderers are created once and reused for every frame of that size; sharing one between the
    front and wrist cameras also saves a context switch per frame (about 10 % at 480×640).
    """

    def __init__(self, model: mujoco.MjModel):
        self._model = model
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def render(self, data: mujoco.MjData, camera: str, height: int, width: int) -> np.ndarray:
        """Render ``camera`` as an ``(height, width, 3)`` uint8 array."""
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = self._create(height, width)
        renderer = self._renderers[key]
        renderer.update_scene(data, camera=camera)
        return renderer.render()

    def _create(self, height: int, width: int) -> mujoco.Renderer:
        max_width, max_height = self._model.vis.global_.offwidth, self._model.vis.global_.offheight
        if width > max_width or height > max_height:
            raise ValueError(
                f"Cannot render {height}x{width}: the largest image this scene renders is "
                f"{max_height}x{max_width}. Ask for a smaller size, or raise offwidth/offheight in "
                "the <visual><global> element of so100.xml (larger buffers render every frame slower)."
            )
        try:
            return mujoco.Renderer(self._model, height=height, width=width)
        except Exception as error:
            raise RuntimeError(_install_hint(os.environ.get("MUJOCO_GL", ""))) from error

    def close(self) -> None:
        """Free the OpenGL contexts."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
