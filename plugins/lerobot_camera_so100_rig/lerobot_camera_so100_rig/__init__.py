"""Importing this module registers the virtual rig's camera type ``so100_rig`` with LeRobot.

The rig itself runs in its own process (``python -m course_lib.sim.rig``); this camera asks it
for frames. The code lives in ``course_lib.sim.rig.camera``; this package only makes LeRobot's
plugin discovery import it.
"""

import course_lib.sim.rig.camera  # noqa: F401
