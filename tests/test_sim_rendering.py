"""The headless GL backend is configured and usable."""

import os

import pytest

from course_lib.sim import check_renderer
from course_lib.sim import rendering


def test_backend_is_chosen_before_mujoco_loads():
    assert os.environ["MUJOCO_GL"] in rendering.GL_PACKAGES


def test_check_renderer_passes_here():
    check_renderer()


def test_render_failure_names_the_package_and_variable(monkeypatch):
    class BrokenRenderer:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("no display")

    monkeypatch.setattr(rendering.mujoco, "Renderer", BrokenRenderer)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(RuntimeError, match="libosmesa6") as error:
        check_renderer()
    assert "MUJOCO_GL" in str(error.value)


def test_an_image_larger_than_the_scene_allows_names_the_limit():
    from course_lib.sim import SO100Sim

    sim = SO100Sim()
    sim.reset(0)
    with pytest.raises(ValueError, match=r"960x1280.*largest image this scene renders is 480x640"):
        sim.render("front", 960, 1280)
    sim.close()
