"""Test-wide settings: never touch the model hub, keep torch to the machine's two cores."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("COURSE_SCALE", "smoke")

import torch  # noqa: E402  (after the environment is set)

torch.set_num_threads(2)

# The synthetic dataset's fixtures (good_root, good_dataset) are available to every test module.
pytest_plugins = ["dataset_fixtures"]
