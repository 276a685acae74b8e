"""Fine-tuning a vision-language-action model the OpenVLA way, one module per idea.

* :mod:`~course_lib.vla.action_tokenizer` -- continuous actions/states <-> 256 bins <-> the last 256 token ids.
* :mod:`~course_lib.vla.base` -- a small LLaVA (SigLIP + projector + Llama) and its BPE tokenizer, built locally.
* :mod:`~course_lib.vla.prompt` -- OpenVLA's prompt (+ a state line), labels only on actions, fast batches.
* :mod:`~course_lib.vla.inference` -- greedy decoding restricted to action tokens, with a KV cache.
* :mod:`~course_lib.vla.lora` -- LoRA adapters on the language model; saving, loading, merging.
* :mod:`~course_lib.vla.quantize` -- 8-bit and 4-bit (NF4) loading with bitsandbytes; memory footprints.
* :mod:`~course_lib.vla.hub` -- the real OpenVLA-7B from the hub (GPU + transformers < 4.50; not run here).
* :mod:`~course_lib.vla.questions` -- "where is the <colour> cube?": the base learns to see before it acts.
* :mod:`~course_lib.vla.vlm` -- the VLM stage on labelled renders (:mod:`~course_lib.vla.stage_loop`: the loop it
  shares with SmolVLM's stage).
* :mod:`~course_lib.vla.data` -- dataset frames decoded once, resized, cached; action chunks; the split.
* :mod:`~course_lib.vla.train` / :mod:`~course_lib.vla.checkpoints` -- one loop for pretrain, scratch, full
  and LoRA runs; what a run saves and resumes from.
* :mod:`~course_lib.vla.policy` -- a trained VLA as a batched rollout policy for :mod:`course_lib.rollout`.
* :mod:`~course_lib.vla.datasets` / :mod:`~course_lib.vla.study` -- the held-out protocol and the study that
  compares base + LoRA, the same model from scratch, and ACT.
* :mod:`~course_lib.vla.plots` -- the notebook's figures.

Nothing is imported here: import the module you need. (``hub`` must stay importable in the separate
OpenVLA environment, whose transformers 4.40 lacks classes the course's own model uses.)
"""
