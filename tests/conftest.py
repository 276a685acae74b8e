"""Test-wide settings: never touch the model hub, keep torch to the machine's two cores."""

import os
import tempfile
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("COURSE_SCALE", "smoke")

import pytest  # noqa: E402
import torch  # noqa: E402  (after the environment is set)

from course_lib.scheduling import normal_priority  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(autouse=True)
def back_to_normal_priority():
    """A test that encodes video may leave pytest's threads real-time (see ``course_lib.scheduling``);
    every kernel nbmake then starts would inherit it and, busy-waiting on the simulated servo bus,
    starve the rig that must answer it (CI: "There is no status packet!" in 01_calibrate)."""
    yield
    normal_priority()

# The synthetic dataset's fixtures (good_root, good_dataset) are available to every test module.
pytest_plugins = ["dataset_fixtures"]


@pytest.fixture
def short_dir():
    """A folder with a short path: pytest's ``tmp_path`` can exceed the 107 bytes a socket path may have."""
    with tempfile.TemporaryDirectory(prefix="deploy-") as folder:
        yield Path(folder)


@pytest.fixture
def socket_path(short_dir: Path) -> Path:
    return short_dir / "policy.sock"
