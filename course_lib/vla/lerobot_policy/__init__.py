"""The course VLA as a LeRobot policy type, ``course_vla``: ``lerobot-eval``/``lerobot-rollout --policy.path``.

LeRobot loads a policy from a folder whose ``config.json`` names its type; a VLA run's ``best/`` already
holds transformers' ``config.json``. So a run is *exported* once: ``python -m
course_lib.vla.lerobot_policy.export <run>`` writes LeRobot's ``config.json`` (``type: course_vla``, the
model folder ``best`` relative to it) and the processor files into the run folder, beside ``best/``;
then ``--policy.path=<run>`` works. The modules follow LeRobot's naming convention, which is how it
finds the policy class and the processors of a plugin type:

* :mod:`~.configuration_course_vla` -- :class:`CourseVLAConfig` (importing it registers the type);
* :mod:`~.modeling_course_vla` -- :class:`CourseVLAPolicy`, a wrapper around :class:`course_lib.vla.policy.VLAPolicy`;
* :mod:`~.processor_course_vla` -- batch and device steps only: the VLA normalises with its own tokenizers;
* :mod:`~.export` -- the command above.

The distribution ``plugins/lerobot_policy_course_vla`` makes LeRobot's CLIs import the configuration.
"""
