"""Where a trained policy lives on disk, and how it is loaded with its processors.

Only the loaders import LeRobot and torch (inside the functions): recognising a folder must stay
instant for ``python -m course_lib.evaluate --help`` and for a mistyped path.
"""

from __future__ import annotations

from pathlib import Path

PRETRAINED_MODEL_DIR = "pretrained_model"  # lerobot.utils.constants.PRETRAINED_MODEL_DIR
CHECKPOINT_LINKS = ("best", "last")
"""Where a run folder keeps its model: ``best`` (course_lib.train) first, else ``last`` (``lerobot-train``)."""
RUN_FILE = "vla_run.json"  # course_lib.vla.checkpoints.RUN_FILE, named here so this check imports no torch


def resolve_checkpoint(path: Path) -> Path:
    """Accept a run folder, a checkpoint folder (``best``, ``000500``) or its ``pretrained_model``.

    A run folder of ``course_lib.train`` gives its ``best`` checkpoint; one of ``lerobot-train``
    (``outputs/train/...``) has no ``best``, only ``last``, which is then what is evaluated.
    """
    path = Path(path)
    run_checkpoints = [path / "checkpoints" / link / PRETRAINED_MODEL_DIR for link in CHECKPOINT_LINKS]
    for candidate in (*run_checkpoints, path / PRETRAINED_MODEL_DIR, path):
        if (candidate / "config.json").is_file():
            return candidate
    raise FileNotFoundError(
        f"No trained policy under {path}: expected <run>/checkpoints/best/{PRETRAINED_MODEL_DIR}/config.json "
        f"(course_lib.train) or <run>/checkpoints/last/{PRETRAINED_MODEL_DIR}/config.json (lerobot-train). "
        "Train one first, or pass the checkpoint folder itself."
    )


def is_vla_run(path: Path) -> bool:
    """Whether ``path`` is a run (or its ``best/``/``last/``) of ``course_lib.vla.train``."""
    path = Path(path)
    return (path / RUN_FILE).is_file() or (path / "best" / RUN_FILE).is_file()


def load_policy(checkpoint: Path, device: str = "cpu", n_action_steps: int | None = None,
                temporal_ensemble: float | None = None, base_dir: Path | None = None):
    """Policy and its saved pre/post-processors (the training statistics travel with the model).

    ``base_dir`` is the base a LoRA checkpoint is applied to, in place of the one it recorded (moved).
    A SmolVLA checkpoint finds the course's backbone in this checkout even if it names an older place.

    ``n_action_steps`` changes how many actions of each predicted chunk run before the policy looks
    at the scene again: an inference setting, so a trained policy can be evaluated with several.
    ``temporal_ensemble`` (ACT only; ACT's paper uses 0.01) predicts a chunk at every step and runs
    a weighted average of every chunk's action for that step, older chunks weighing more.
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import get_policy_class, make_pre_post_processors

    from course_lib.smolvla.backbone import every_weight_from_the_checkpoint, resolve_backbone_paths

    model_dir = resolve_checkpoint(checkpoint)
    policy_config = PreTrainedConfig.from_pretrained(model_dir)
    tokenizer_overrides = resolve_backbone_paths(policy_config)
    if n_action_steps is not None:
        set_n_action_steps(policy_config, n_action_steps)
    if temporal_ensemble is not None:
        set_temporal_ensemble(policy_config, temporal_ensemble)
    policy_config.device = device
    policy_config.pretrained_path = model_dir
    every_weight_from_the_checkpoint(policy_config)
    if getattr(policy_config, "use_peft", False):
        policy = load_merged_adapter(model_dir, policy_config, base_dir)
    else:
        policy = get_policy_class(policy_config.type).from_pretrained(model_dir, config=policy_config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_config, pretrained_path=model_dir,
        preprocessor_overrides={"device_processor": {"device": device}, **tokenizer_overrides},
    )
    return policy, preprocessor, postprocessor


def set_n_action_steps(policy_config, n_action_steps: int) -> None:
    horizon = getattr(policy_config, "chunk_size", None) or policy_config.horizon
    if not 1 <= n_action_steps <= horizon:
        raise ValueError(f"n_action_steps must be between 1 and the predicted chunk's {horizon} steps, "
                         f"got {n_action_steps}.")
    policy_config.n_action_steps = n_action_steps


def set_temporal_ensemble(policy_config, coefficient: float) -> None:
    if not hasattr(policy_config, "temporal_ensemble_coeff"):
        raise ValueError(f"temporal ensembling is an ACT setting; this checkpoint is a {policy_config.type} "
                         "policy: drop --temporal-ensemble (try --n-action-steps instead)")
    if coefficient < 0:
        raise ValueError(f"the temporal ensemble's coefficient must be >= 0 (ACT uses 0.01), got {coefficient}")
    policy_config.temporal_ensemble_coeff = coefficient
    policy_config.n_action_steps = 1  # LeRobot's ACT requires it: a new chunk every step


def load_merged_adapter(model_dir: Path, policy_config, base_dir: Path | None = None):
    """A LoRA checkpoint (``--peft``) as one plain policy: the base it names, with the adapters merged in.

    Merging folds ``B @ A`` into each adapted weight, so inference costs what the base costs; the
    adapter folder itself stays small. ``policy_config`` (the fine-tuned run's, with any inference
    overrides) replaces the base's config; ``base_dir`` replaces the base path the adapter recorded.
    """
    from lerobot.policies import get_policy_class
    from peft import PeftConfig, PeftModel

    base_path = str(base_dir) if base_dir else PeftConfig.from_pretrained(model_dir).base_model_name_or_path
    if not base_path:
        raise ValueError(f"The adapter in {model_dir} names no base policy to load it on: pass --base-dir (base_dir=).")
    if (base_dir or Path(base_path).is_absolute()) and not Path(base_path).is_dir():
        raise FileNotFoundError(f"The adapter in {model_dir} was trained on the base {base_path}, which is not there. "
                                "Pass --base-dir (base_dir=) the folder that base is in now, or retrain the adapter.")
    policy_config.use_peft = False
    base = get_policy_class(policy_config.type).from_pretrained(base_path, config=policy_config)
    return PeftModel.from_pretrained(base, str(model_dir)).merge_and_unload()

