"""The so100-course library: one package per course stage, named like its notebook.

==========================  ==============================  ========================================================
stage                       package                         notebook
==========================  ==============================  ========================================================
set up, check the machine   ``doctor``, ``config``          ``00_setup``
calibrate                   ``calibration/``                ``01_calibrate``
record demonstrations       ``record/`` (``salvage/``)      ``02_record``
inspect and validate        ``datasets/``                   ``03_inspect``
train ACT / Diffusion       ``train/``                      ``04_finetune``
fine-tune a VLA             ``vla/``, ``smolvla/``          ``04b_finetune_vla``
evaluate                    ``evaluate/``, ``rollout``      ``05_evaluate``
deploy                      ``deploy/``                     ``06_deploy``
==========================  ==============================  ========================================================

Below every stage: ``sim/`` (the simulated SO-100: scene, expert, looks and their randomization, the virtual
servo bus and rig), ``scenes`` (what a seeded episode is, and the named suites), ``robots/`` and
``teleoperators/`` (LeRobot's plugin classes), ``evaluate.stats`` and ``evaluate.paired`` (Wilson, McNemar),
``checks``, ``cli`` and ``plots``. ``bench/`` holds the ``python -m course_lib.bench <stage>`` benchmarks. A stage
imports what lies below it, and no module imports one that imports it back: ``tests/test_import_circles.py`` fails
on any circle, imports inside functions counted.

Importing the library stays light (LeRobot's CLIs import it through the plugin): each module imports LeRobot,
torch and MuJoCo where it uses them.
"""

from course_lib.cli import quiet_unactionable_warnings
from course_lib.config import default_hub_offline

default_hub_offline()  # before any course module imports huggingface_hub, which reads it once
quiet_unactionable_warnings()
