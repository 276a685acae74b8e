"""Train an ACT or Diffusion policy on a recorded dataset, with the habits that make results trustworthy.

Everything heavy comes from LeRobot: the policy classes (``make_policy``), the normalising
pre/post-processors (``make_pre_post_processors``), the AdamW optimizer and cosine-with-warm-up
scheduler configs, the training step (``update_policy`` from ``lerobot-train``), the episode-aware
sampler and the checkpoint layout (``save_checkpoint`` / ``load_training_state``). What this package
adds is what a course needs around them, one module per idea:

* an **episode-level validation split** (saved next to the dataset by :mod:`course_lib.datasets`)
  and a validation loss every ``eval_every`` steps, because the training loss alone cannot tell
  memorising from learning (:mod:`.data`, :mod:`.loop`);
* **early stopping** after ``patience`` evaluations without improvement, and the **best**
  checkpoint (lowest validation loss) linked as ``checkpoints/best``, not merely the last one
  (:mod:`.early_stopping`);
* **resume** after an interruption: run the same command again and training continues at the
  saved step; a different config is refused, naming the fields that differ (:mod:`.checkpoints`);
* clear errors for a dataset that lacks a feature the policy wants, for a validation split that is
  empty or too small, and a stop (keeping the last good checkpoint) when the loss turns NaN;
* TensorBoard logs (train/val loss, learning rate, gradient norm) in ``<output_dir>/tensorboard``,
  W&B only when asked for (``--wandb``).

The config and presets are in :mod:`.config`, LeRobot's pieces are built in :mod:`.policy`, the
short run before a long one is :mod:`.sanity`, the loss plot :mod:`.plots`.

Command line (:mod:`.command`; one process, CPU or one GPU)::

    python -m course_lib.train --dataset-root workspace/datasets/pick_red --policy act \\
        --scale workshop --output-dir workspace/checkpoints/act_pick_red

The same entry point runs under Hugging Face Accelerate, which handles device placement, DDP and
mixed precision::

    accelerate launch --num_processes 1 -m course_lib.train --dataset-root ... --policy act
    accelerate launch --multi_gpu --num_processes 4 --mixed_precision bf16 \\
        -m course_lib.train --dataset-root ... --policy act --scale full

With N processes every step sees N × ``batch_size`` samples; only the main process logs and writes
checkpoints.
"""

from dataclasses import replace  # to vary a frozen TrainConfig: replace(config, lr=1e-4)

from course_lib.train.config import CAMERA_FEATURES, PRIVILEGED_FEATURES, PolicyType, TrainConfig, preset
from course_lib.train.early_stopping import EarlyStopping
from course_lib.train.data import (
    check_base_matches_dataset,
    check_inputs_vary,
    episode_dataset,
    load_or_make_split,
    select_input_features,
    unread_videos,
)
from course_lib.train.policy import policy_config_for, saved_policy_config, wrap_with_peft
from course_lib.train.checkpoints import COURSE_CONFIG_FILE
from course_lib.train.loop import GRAD_NORM_WINDOW, Run, TrainResult, gradient_spike, train
from course_lib.train.sanity import SanityReport, sanity_run
from course_lib.train.plots import plot_losses
from course_lib.train.command import main, parse_args
