"""SmolVLA the LeRobot way: LeRobot's own policy on a tiny SmolVLM backbone built locally.

* :mod:`~course_lib.smolvla.backbone` -- the tiny SmolVLM folder (config, tokenizer, processor) LeRobot loads.
* :mod:`~course_lib.smolvla.vlm` -- the VLM stage: that SmolVLM learns to see on labelled renders first
  (:mod:`~course_lib.smolvla.questions`: the frames, questions and answers it trains on).
* :mod:`~course_lib.smolvla.study` -- SmolVLA pretrained on it, then LoRA / full fine-tune / scratch, measured
  (:mod:`~course_lib.smolvla.tables`: its results beside the OpenVLA recipe's and ACT's).

Nothing is imported here: import the module you need.
"""
