"""Importing this module registers the course's VLA with LeRobot as ``--policy.type=course_vla``.

LeRobot then finds ``CourseVLAPolicy`` and its processors beside the configuration, by its naming
convention (``configuration_`` -> ``modeling_``, ``processor_``). A run becomes a ``--policy.path``
folder with ``python -m course_lib.vla.lerobot_policy.export <run>``. The code lives in
``course_lib.vla.lerobot_policy``; this package only makes LeRobot's plugin discovery import it.
"""

import course_lib.vla.lerobot_policy.configuration_course_vla  # noqa: F401
