"""Importing this module registers the course's simulated SO-100 with LeRobot.

One plugin registers all three kinds, because they share one in-process simulation:
``--robot.type=so100_sim``, ``--teleop.type=so100_expert_leader`` / ``so100_slider_leader`` and
``--env.type=so100_sim``. The code lives in ``course_lib``; this package only makes LeRobot's
plugin discovery import it.
"""

import course_lib.envs  # noqa: F401
import course_lib.robots  # noqa: F401
import course_lib.teleoperators  # noqa: F401
