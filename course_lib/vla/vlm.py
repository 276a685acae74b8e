"""The VLM stage: teach the base to see on labelled renders before it ever sees an action.

OpenVLA starts from Prismatic, SmolVLA from SmolVLM2: vision-language models that already find and name
objects. The course's base starts from random weights, so it gets the same start the same way -- a plain
image-text model trained on questions about scenes (:mod:`course_lib.vla.renders`, :mod:`course_lib.vla.questions`),
with no action in sight. Its vision tower then already localises cubes of every colour when the robot
demonstrations arrive (``VLATrainConfig.init_dir``), and the action data only has to teach the motion.

The run resumes after a kill (``last/`` holds the optimizer and the step), keeps the model that locates cubes
best on scenes no training shard holds (``best/``), and reports, on those unseen scenes, the quantities a
learner can read: how far off its "where is the <colour> cube?" answers are in millimetres, per colour, and
how often it answers the yes/no and "which cubes" questions right.

Command line (the study runs it with these settings; ``--minutes`` bounds a notebook's wait)::

    python -m course_lib.vla.vlm --output-dir workspace/checkpoints/vlm_resnet --steps 6000 --threads 1
    python -m course_lib.vla.vlm --output-dir workspace/checkpoints/vlm_vit --vision-tower vit --steps 6000
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from course_lib import cli
from course_lib.vla.base import IMAGE_WIDTH_HELP, BaseModelConfig
from course_lib.vla.stage_loop import RenderStageSchedule
from course_lib.vla.vision_report import (  # noqa: F401  (the stage's measures, importable from here too)
    average_answer_mm, localisation_errors_mm, model_images, vision_report, where_answers)

log = logging.getLogger(__name__)

VLM_FILE = "vlm_progress.json"
STATE_FILE = "training_state.pt"


@dataclass
class VLMStageConfig(RenderStageSchedule):
    """One VLM-stage run: the architecture, and the schedule every stage on renders shares."""

    model: BaseModelConfig = field(default_factory=BaseModelConfig)
    number_l1_weight: float = 5.0
    """Weight of :func:`course_lib.vla.losses.expected_bin_l1` beside the cross-entropy on number answers."""

    def to_json(self) -> dict:
        values = {**asdict(self), "model": self.model.to_dict()}
        return json.loads(json.dumps(values, default=str))


# ── The run ─────────────────────────────────────────────────────────────────────────────────


@dataclass
class VLMStageResult:
    output_dir: Path
    step: int
    best_step: int | None
    best_where_mm: float
    history: list[dict]
    stop_reason: str
    wall_s: float
    step_ms: float

    @property
    def best_dir(self) -> Path:
        return self.output_dir / "best"

    def __str__(self) -> str:
        return (f"vlm: {self.stop_reason} at step {self.step} after {self.wall_s / 60:.1f} min ({self.step_ms:.0f} "
                f"ms/step); best where-error {self.best_where_mm:.1f} mm on unseen scenes at step {self.best_step}; "
                f"kept: {self.best_dir}")


class VLMRun:
    """The model, its optimizer, the current shard and the fixed unseen scenes it is measured on."""

    def __init__(self, config: VLMStageConfig, progress: bool):
        import torch

        from course_lib.vla.base import build_base_model, build_processor, instruction_corpus, train_text_tokenizer
        from course_lib.vla.renders import fresh_scenes

        self.config, self.progress = config, progress
        if config.threads:
            torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        last = config.output_dir / "last"
        if (last / STATE_FILE).is_file():
            self.check_same_config()
            self.model, self.processor = load_vlm(last)
        else:
            tokenizer = train_text_tokenizer(instruction_corpus())
            self.model, self.processor = build_base_model(config.model, tokenizer), build_processor(config.model, tokenizer)
        self.seeing_head = self.build_seeing_head(last)
        parameters = list(self.model.parameters()) + list(self.seeing_head.parameters() if self.seeing_head else [])
        self.optimizer = torch.optim.AdamW(parameters, lr=config.lr)
        self.step, self.history, self.best = 0, [], (math.inf, None)
        if (last / STATE_FILE).is_file():
            self.restore(last)
        self.eval_renders = fresh_scenes(config.eval_scenes)
        self.shard_index, self.shard, self.shard_images = -1, None, None
        config.output_dir.mkdir(parents=True, exist_ok=True)
        (config.output_dir / "vlm_config.json").write_text(json.dumps(config.to_json(), indent=2))

    def build_seeing_head(self, last: Path):
        """The tower's localisation head (None when ``seeing_weight`` is 0), restored from ``last/`` on resume."""
        from safetensors.torch import load_model

        from course_lib.vla.seeing import HEAD_FILE, SeeingHead

        if not self.config.seeing_weight:
            return None
        head = SeeingHead(self.model.config.text_config.hidden_size)
        if (last / HEAD_FILE).is_file():
            load_model(head, last / HEAD_FILE)
        return head

    def check_same_config(self) -> None:
        """Refuse to resume with other settings; a setting added since the run was saved takes the value that
        reproduces that run (no seeing head: it came later)."""
        from course_lib.vla.train_config import saved_with_defaults

        before_the_setting = VLMStageConfig(output_dir=self.config.output_dir, seeing_weight=0.0, tower_steps=0)
        saved = saved_with_defaults(self.config.output_dir / "vlm_config.json", before_the_setting.to_json())
        current = self.config.to_json()
        differ = sorted(k for k in current if k not in ("output_dir", "threads", "max_minutes", "render_cache")
                        and saved.get(k) != current[k])
        if differ:
            raise ValueError(f"{self.config.output_dir} holds a VLM run with other settings ({', '.join(differ)} "
                             "differ). Pick a new --output-dir, or delete that folder to start over.")

    def restore(self, last: Path) -> None:
        import torch

        state = torch.load(last / STATE_FILE, weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        saved = json.loads((self.config.output_dir / VLM_FILE).read_text())
        self.step, self.history = saved["step"], saved["history"]
        self.best = (saved["best_where_mm"], saved["best_step"])
        self.rng.bit_generator.state = saved["numpy_rng"]
        log.info("Resuming %s at step %d.", self.config.output_dir, self.step)

    def current_shard(self):
        from course_lib.vla.renders import load_shard

        index = self.config.shard_for_step(self.step)
        if index != self.shard_index:
            self.shard = load_shard(self.config.cache, index)
            self.shard_images = model_images(self.processor, self.shard.images)
            self.shard_index = index
        return self.shard, self.shard_images

    @property
    def seeing_only(self) -> bool:
        """Still in the first ``tower_steps``, where only the tower learns to point."""
        return self.step < self.config.tower_steps

    def tower_loss(self, renders, images: np.ndarray, indices: np.ndarray):
        """The seeing loss alone, from the image tokens only: the language model does not run."""
        import torch

        from course_lib.vla.prompt import pixel_values_from_frames
        from course_lib.vla.seeing import normalised_targets, seeing_loss

        features = self.model.model.get_image_features(pixel_values=pixel_values_from_frames(self.processor, images))
        tokens = torch.stack(list(features.pooler_output))
        return seeing_loss(self.seeing_head, tokens, normalised_targets(renders, indices))

    def answer_loss(self, renders, images: np.ndarray, indices: np.ndarray):
        """Cross-entropy (+ the expected-bin term) on the answers, and the weighted seeing loss beside it."""
        from course_lib.vla.losses import expected_bin_l1
        from course_lib.vla.questions import position_tokenizer, scene_question_batch
        from course_lib.vla.seeing import image_tokens_of, normalised_targets, seeing_loss
        from course_lib.vla.augment import random_shift

        batch = scene_question_batch(self.processor, random_shift(images, self.rng), renders, indices, self.rng)
        output = self.model(**batch)
        loss = output.loss + self.config.number_l1_weight * expected_bin_l1(
            output.logits, batch["labels"], position_tokenizer(len(self.processor.tokenizer)).token_range)
        if self.seeing_head is not None:
            tokens = image_tokens_of(output, len(indices))
            loss = loss + self.config.seeing_weight * seeing_loss(self.seeing_head, tokens,
                                                                  normalised_targets(renders, indices))
        return loss

    def train_step(self) -> float:
        import torch

        from course_lib.vla.train_config import learning_rate

        renders, images = self.current_shard()
        self.model.train()
        indices = self.rng.integers(0, len(renders), size=self.config.batch_size)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.step, self.config)
        loss_of = self.tower_loss if self.seeing_only else self.answer_loss
        loss = loss_of(renders, images[indices], indices)
        if not torch.isfinite(loss):
            return loss.item()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for group in self.optimizer.param_groups for p in group["params"]],
                                       self.config.grad_clip_norm)
        self.optimizer.step()
        self.step += 1
        return loss.detach().item()

    def measure(self) -> dict:
        """The vision report on the unseen scenes; while only the tower learns, just its pointer (no answers yet)."""
        if self.seeing_only or self.step == self.config.tower_steps > 0:
            from course_lib.vla.vision_report import seeing_report

            images = model_images(self.processor, self.eval_renders.images)
            return {"scenes": len(self.eval_renders),
                    **seeing_report(self.model, self.processor, self.seeing_head, images, self.eval_renders)}
        return vision_report(self.model, self.processor, self.eval_renders, seeing_head=self.seeing_head)

    def evaluate_and_save(self, loss: float) -> dict:
        import torch

        report = {"step": self.step, "train_loss": loss, **self.measure()}
        self.history.append(report)
        if "where_mm_mean" in report and report["where_mm_mean"] < self.best[0]:
            self.best = (report["where_mm_mean"], self.step)
            save_vlm(self.config.output_dir / "best", self.model, self.processor, self.config, self.step)
        save_vlm(self.config.output_dir / "last", self.model, self.processor, self.config, self.step,
                 {"optimizer": self.optimizer.state_dict(), "torch_rng": torch.get_rng_state()}, self.seeing_head)
        progress = {"step": self.step, "history": self.history, "best_where_mm": self.best[0],
                    "best_step": self.best[1], "numpy_rng": self.rng.bit_generator.state}
        (self.config.output_dir / VLM_FILE).write_text(json.dumps(progress, indent=2))
        return report


def save_vlm(folder: Path, model, processor, config: VLMStageConfig, step: int, training_state: dict | None = None,
             seeing_head=None) -> None:
    """Weights (safetensors), processor and sizes, replaced only once complete; a VLA pretraining run starts from it.

    ``training_state`` and ``seeing_head`` are what a resumed run needs besides the model; a VLA never reads them.
    """
    import shutil

    import torch

    from course_lib.vla.base import COURSE_FILE, LAYOUT_VERSION

    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    model.save_pretrained(partial, safe_serialization=True)
    processor.save_pretrained(partial)
    metadata = {"stage": "vlm", "step": step, "steps": config.steps, "seed": config.seed}
    (partial / COURSE_FILE).write_text(json.dumps({"layout_version": LAYOUT_VERSION, "config": config.model.to_dict(),
                                                   "metadata": metadata}, indent=2))
    if training_state is not None:
        torch.save(training_state, partial / STATE_FILE)
    if seeing_head is not None:
        from safetensors.torch import save_model

        from course_lib.vla.seeing import HEAD_FILE

        save_model(seeing_head, partial / HEAD_FILE)
    shutil.rmtree(folder, ignore_errors=True)
    partial.rename(folder)


def load_vlm(folder: Path):
    """``(model, processor)`` of a VLM-stage checkpoint (or of any saved base: its vision-language part)."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from course_lib.vla.base import load_model_config

    load_model_config(folder)  # an older layout is refused with the rebuild command
    processor = AutoProcessor.from_pretrained(folder)
    processor.tokenizer.padding_side = "left"
    return AutoModelForImageTextToText.from_pretrained(folder), processor


def train_vlm(config: VLMStageConfig, progress: bool = True) -> VLMStageResult:
    """Train on render questions, measure on unseen scenes every ``eval_every`` steps; resumes from ``last/``."""
    from course_lib.vla.stage_loop import drive_stage

    start = time.perf_counter()
    run = VLMRun(config, progress)
    stop_reason, step_ms = drive_stage(run, config, "vlm stage", progress, start)
    return VLMStageResult(config.output_dir, run.step, run.best[1], run.best[0], run.history, stop_reason,
                          time.perf_counter() - start, step_ms)


# ── Command line ────────────────────────────────────────────────────────────────────────────


def _main(argv: list[str]) -> int:
    parser = cli.parser("Train the course VLA's vision-language stage on labelled simulator renders.",
                        prog="python -m course_lib.vla.vlm")
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--vision-tower", choices=["resnet", "vit"], default="resnet")
    parser.add_argument("--tiny", action="store_true", help="the tiny test architecture")
    parser.add_argument("--resnet-stride", type=int, choices=[32, 16], default=32, help="pixels per image token")
    parser.add_argument("--image-width", type=cli.at_least(1), help=IMAGE_WIDTH_HELP)
    parser.add_argument("--render-cache", type=Path)
    positive = cli.at_least(1)
    for name, kind in (("steps", positive), ("batch-size", positive), ("lr", float), ("seeing-weight", float),
                       ("tower-steps", cli.at_least(0)),
                       ("eval-every", positive),
                       ("eval-scenes", positive), ("scene-passes", positive), ("max-minutes", float),
                       ("seed", int), ("threads", positive)):
        parser.add_argument(f"--{name}", type=kind)
    args = vars(parser.parse_args(argv))
    del args["traceback"]
    tower, tiny, stride = args.pop("vision_tower"), args.pop("tiny"), args.pop("resnet_stride")
    model = BaseModelConfig.tiny(tower) if tiny else BaseModelConfig(vision_tower=tower, resnet_stride=stride)
    model = replace(model, image_width=args.pop("image_width"))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("course_lib").setLevel(logging.INFO)
    result = train_vlm(VLMStageConfig(model=model, **{k: v for k, v in args.items() if v is not None}))
    print(result)
    print(f"vlm_where_mm={result.best_where_mm:.2f}")
    return 0 if result.stop_reason != "nan_loss" else 1


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
