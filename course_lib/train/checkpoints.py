"""Checkpoints and resume: LeRobot's checkpoint layout plus the course's progress, ``best`` and ``last`` links.

Running the same command again after an interruption continues at the saved step; a run with a
different config is refused, naming the fields that differ (those of ``RESUME_MAY_CHANGE`` may).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

from course_lib.train.config import INFERENCE_OPTIONS, RESUME_MAY_CHANGE, TrainConfig
from course_lib.train.early_stopping import EarlyStopping


BEST_CHECKPOINT_LINK = "best"
COURSE_CONFIG_FILE = "course_train_config.json"
PROGRESS_FILE = "course_progress.json"


def checkpoints_dir(output_dir: Path) -> Path:
    from lerobot.utils.constants import CHECKPOINTS_DIR

    return Path(output_dir) / CHECKPOINTS_DIR


def comparable(saved_config: dict) -> dict:
    """A saved config with the dataset named by its folder, not by the absolute path it had.

    A teacher prepares a workspace and copies it to each learner's machine, at another path; the
    dataset is still the same one (``check_split`` refuses one whose episodes changed).
    """
    return {**saved_config, "dataset_root": Path(saved_config["dataset_root"]).name}


def learning_settings(values: dict) -> dict:
    """The fields that decide what a run learns: a field that an older course version did not save takes
    its default, and the fields (``RESUME_MAY_CHANGE``) and ``policy_options`` (``INFERENCE_OPTIONS``)
    that a resumed run may change are left out."""
    defaults = TrainConfig(dataset_root=Path(), output_dir=Path()).to_json()
    values = {name: value for name, value in comparable({**defaults, **values}).items()
              if name not in RESUME_MAY_CHANGE}
    options = {key: value for key, value in values["policy_options"].items() if key not in INFERENCE_OPTIONS}
    return {**values, "policy_options": options}


def check_same_config(config: TrainConfig, output_dir: Path) -> None:
    """Resuming is only honest with the config that wrote the checkpoints."""
    saved = learning_settings(json.loads((Path(output_dir) / COURSE_CONFIG_FILE).read_text()))
    current = learning_settings(config.to_json())
    differing = [name for name in current if saved.get(name) != current[name]]
    if differing:
        details = "; ".join(f"{name}: saved {saved.get(name)!r}, now {current[name]!r}" for name in differing)
        raise ValueError(
            f"{output_dir} holds a run with a different config ({details}). Use the same settings to "
            "resume, or choose a new --output-dir for a new run."
        )


def load_weights(policy, folder: Path) -> None:
    """Put a checkpoint's weights into ``policy``: the whole model, or only its adapters (PEFT)."""
    from safetensors.torch import load_file, load_model

    if (folder / "adapter_model.safetensors").exists():
        from peft import set_peft_model_state_dict

        set_peft_model_state_dict(policy, load_file(folder / "adapter_model.safetensors"))
    else:
        load_model(policy, str(folder / "model.safetensors"))


def save_progress(checkpoint_dir: Path, stopper: EarlyStopping, train_losses: list) -> None:
    from lerobot.utils.constants import TRAINING_STATE_DIR

    state = {**asdict(stopper), "train_losses": train_losses}
    (checkpoint_dir / TRAINING_STATE_DIR / PROGRESS_FILE).write_text(json.dumps(state))


def load_progress(checkpoint_dir: Path) -> tuple[EarlyStopping, list[tuple[int, float]]]:
    from lerobot.utils.constants import TRAINING_STATE_DIR

    state = json.loads((checkpoint_dir / TRAINING_STATE_DIR / PROGRESS_FILE).read_text())
    train_losses = [tuple(pair) for pair in state.pop("train_losses")]
    stopper = EarlyStopping(**state)
    stopper.history = [tuple(pair) for pair in stopper.history]
    return stopper, train_losses


def link(checkpoint_dir: Path, name: str) -> None:
    """Point ``checkpoints/<name>`` at a step folder with a relative symlink, like LeRobot's ``last``.

    The new link is made beside the old one and renamed over it, so a kill at any moment leaves
    either the old link or the new one, never none (LeRobot's ``update_last_checkpoint`` deletes
    first, and a run killed in between would start again from step 0).
    """
    staged = checkpoint_dir.parent / f".{name}.new"
    if staged.is_symlink():
        staged.unlink()
    staged.symlink_to(checkpoint_dir.name)
    staged.replace(checkpoint_dir.parent / name)


def prune_checkpoints(folder: Path) -> None:
    """Keep only the ``best`` and ``last`` step folders: checkpoints with optimizer state are large."""
    from lerobot.utils.constants import LAST_CHECKPOINT_LINK

    keep = {(folder / name).resolve() for name in (BEST_CHECKPOINT_LINK, LAST_CHECKPOINT_LINK)
            if (folder / name).exists()}
    for step_dir in folder.iterdir():
        if not step_dir.is_symlink() and step_dir.resolve() not in keep:
            shutil.rmtree(step_dir)
