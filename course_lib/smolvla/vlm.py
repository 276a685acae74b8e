"""The VLM stage for SmolVLA's backbone: the course's tiny SmolVLM learns to see before SmolVLA reads it.

``lerobot/smolvla_base`` starts from SmolVLM2, a vision-language model that has already learnt from web images
where things are and what they are called. The course's SmolVLM (:mod:`course_lib.smolvla.backbone`) starts from
random weights, and SmolVLA trained on a few hundred demonstrations never learns to find the cube. So, as for
the OpenVLA recipe (:mod:`course_lib.vla.vlm`), the backbone first becomes a plain image-text model on the
simulator's labelled renders (:mod:`course_lib.vla.renders`; all five colours, green too):

1. **See** (``tower_steps``): the vision encoder and the connector learn alone to point at every cube and at the
   gripper, read off the connector's image tokens -- exactly the tokens SmolVLA's action expert attends to --
   by :class:`course_lib.vla.seeing.SeeingHead`.
2. **Talk**: the whole SmolVLM learns to answer "where is the green cube?" in centimetres across the table
   (``" 12 34"``), or ``" none"`` for a colour not on it, with the seeing loss kept beside the answers.

Images reach the model exactly as SmolVLA feeds them: LeRobot's ``resize_with_pad`` (padded at the top and
left to the backbone's square size), then scaled to [-1, 1]. The result is an ordinary transformers folder
(``AutoModelForImageTextToText.from_pretrained`` loads it) that SmolVLA loads with
``--policy.load_vlm_weights=true``. The run resumes after a kill (``last/``) and keeps the model whose answers
are closest on scenes no training shard holds (``best/``).

Command line (the shipped backbone's settings are in ``data/smolvlm_tiny/vlm_stage.json``)::

    python -m course_lib.smolvla.vlm --output-dir workspace/checkpoints/smolvlm_vlm --steps 3000 --tower-steps 2000
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from course_lib import cli
from course_lib.smolvla.backbone import SHIPPED_BACKBONE, BackboneConfig, build_backbone
from course_lib.smolvla.questions import ask_where, image_tokens, parse_answer, pixel_values, question_batch
from course_lib.vla.base import COLOURS
from course_lib.vla.stage_loop import RenderStageSchedule
from course_lib.vla.questions import TABLE_HIGH, TABLE_LOW

PROGRESS_FILE = "vlm_progress.json"
STATE_FILE = "training_state.pt"
STAGE_FILE = "vlm_stage.json"


@dataclass
class SmolVLMStageConfig(RenderStageSchedule):
    """One SmolVLM-stage run: the backbone's sizes, and the schedule every stage on renders shares."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    steps: int = 3000
    tower_steps: int = 2000

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self), default=str))


# ── Measuring on unseen scenes ──────────────────────────────────────────────────────────────


def _mean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def vision_report(model, tokenizer, config: BackboneConfig, renders, seeing_head, answers: bool) -> dict:
    """Seeing-head error (mm) per target and, when ``answers``, the answers' error (mm) per colour on ``renders``.

    An answer that names no position for a cube on the table (``where_missed`` of them) is scored as pointing at
    the middle of the table area: not knowing is worth no more than that. ``none_right`` is the share of
    questions about a colour not on the table (absent, or in the bin) answered ``" none"``.
    """
    from course_lib.vla.seeing import TARGETS, normalised_targets, to_metres
    from course_lib.vla.vision_report import average_answer_mm

    model.eval()
    pixels = pixel_values(renders.images, config.image_size)
    with torch.no_grad():
        seen = to_metres(seeing_head(image_tokens(model, pixels)))
    truth = to_metres(normalised_targets(renders, np.arange(len(renders))))
    seeing = 1000 * np.linalg.norm(seen - truth, axis=-1)
    report = {f"seeing_mm_{t}": _mean(seeing[:, k]) for k, t in enumerate(TARGETS)}
    report["seeing_mm_mean"] = _mean(seeing)
    if not answers:
        return report
    middle = (np.asarray(TABLE_LOW) + np.asarray(TABLE_HIGH)) / 2
    errors, missed, none_right, not_on_table = [], 0, 0, 0
    for k, colour in enumerate(COLOURS):
        answers = ask_where(model, tokenizer, config.image_tokens, pixels, colour)
        said = np.stack([parse_answer(text) for text in answers])
        on_table = renders.on_table[:, k]
        unanswered = np.isnan(said[:, 0])
        missed += int((unanswered & on_table).sum())
        said[unanswered] = middle
        error = 1000 * np.linalg.norm(said[on_table] - renders.cube_xy[on_table, k], axis=-1)
        report[f"where_mm_{colour}"] = _mean(error)
        errors.append(error)
        none_right += int((unanswered & ~on_table).sum())
        not_on_table += int((~on_table).sum())
    everything = np.concatenate(errors)
    report.update(where_mm_mean=_mean(everything), where_mm_p90=float(np.percentile(everything, 90)),
                  where_missed=missed / max(1, len(everything)), none_right=none_right / max(1, not_on_table),
                  average_answer_mm=average_answer_mm(renders))
    return report


# ── The run ─────────────────────────────────────────────────────────────────────────────────


class SmolVLMRun:
    """The model, its seeing head and optimizer, the current shard, and the unseen scenes it is measured on."""

    def __init__(self, config: SmolVLMStageConfig):
        from safetensors.torch import load_model
        from transformers import AutoTokenizer, SmolVLMForConditionalGeneration

        from course_lib.vla.renders import fresh_scenes
        from course_lib.vla.seeing import HEAD_FILE, SeeingHead

        self.config = config
        if config.threads:
            torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        last = config.output_dir / "last"
        resuming = (last / STATE_FILE).is_file()
        if resuming:
            self.refuse_other_settings()
            self.model = SmolVLMForConditionalGeneration.from_pretrained(last)
        else:
            backbone = build_backbone(config.output_dir / "backbone", config.backbone)
            self.model = SmolVLMForConditionalGeneration(
                SmolVLMForConditionalGeneration.config_class.from_pretrained(backbone))
        self.tokenizer = AutoTokenizer.from_pretrained(last if resuming else config.output_dir / "backbone")
        self.seeing_head = SeeingHead(self.model.config.text_config.hidden_size)
        if resuming:
            load_model(self.seeing_head, last / HEAD_FILE)
        self.optimizer = torch.optim.AdamW([*self.model.parameters(), *self.seeing_head.parameters()], lr=config.lr)
        self.step, self.history, self.best = 0, [], (math.inf, None)
        self.started, self.minutes_before = time.perf_counter(), 0.0
        if resuming:
            self.restore(last)
        self.eval_renders = fresh_scenes(config.eval_scenes)
        self.shard_index, self.shard = -1, None
        config.output_dir.mkdir(parents=True, exist_ok=True)
        (config.output_dir / STAGE_FILE).write_text(json.dumps(config.to_json(), indent=2))

    def refuse_other_settings(self) -> None:
        saved = json.loads((self.config.output_dir / STAGE_FILE).read_text())
        current = self.config.to_json()
        differ = sorted(k for k in current if k not in ("output_dir", "threads", "max_minutes", "render_cache")
                        and saved.get(k) != current[k])
        if differ:
            raise ValueError(f"{self.config.output_dir} holds a SmolVLM stage run with other settings "
                             f"({', '.join(differ)} differ). Pick a new --output-dir, or delete that folder "
                             "to start over.")

    def restore(self, last: Path) -> None:
        state = torch.load(last / STATE_FILE, weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        saved = json.loads((self.config.output_dir / PROGRESS_FILE).read_text())
        self.step, self.history = saved["step"], saved["history"]
        self.best = (saved["best_where_mm"], saved["best_step"])
        self.rng.bit_generator.state = saved["numpy_rng"]
        self.minutes_before = self.history[-1].get("minutes", 0.0) if self.history else 0.0

    def current_shard(self):
        from course_lib.vla.renders import load_shard

        index = self.config.shard_for_step(self.step)
        if index != self.shard_index:
            self.shard, self.shard_index = load_shard(self.config.cache, index), index
        return self.shard

    @property
    def seeing_only(self) -> bool:
        return self.step < self.config.tower_steps

    def loss(self, renders, indices: np.ndarray) -> torch.Tensor:
        """The seeing loss alone while only the tower learns; then the answers' cross-entropy beside it."""
        from course_lib.vla.augment import random_shift
        from course_lib.vla.seeing import normalised_targets, seeing_loss

        targets = normalised_targets(renders, indices)
        images = renders.images[indices]
        if self.seeing_only:
            tokens = image_tokens(self.model, pixel_values(images, self.config.backbone.image_size))
            return seeing_loss(self.seeing_head, tokens, targets)
        pixels = pixel_values(random_shift(images, self.rng), self.config.backbone.image_size)
        batch = question_batch(self.tokenizer, self.config.backbone.image_tokens, renders, indices, self.rng)
        output = self.model(**batch, pixel_values=pixels[:, None])
        tokens = output.image_hidden_states.reshape(len(indices), -1, output.image_hidden_states.shape[-1])
        return output.loss + self.config.seeing_weight * seeing_loss(self.seeing_head, tokens, targets)

    def train_step(self) -> float:
        from course_lib.vla.train_config import learning_rate

        renders = self.current_shard()
        self.model.train()
        indices = self.rng.integers(0, len(renders), size=self.config.batch_size)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.step, self.config)
        loss = self.loss(renders, indices)
        if not torch.isfinite(loss):
            return loss.item()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"], self.config.grad_clip_norm)
        self.optimizer.step()
        self.step += 1
        return loss.detach().item()

    def evaluate_and_save(self, loss: float) -> dict:
        minutes = round(self.minutes_before + (time.perf_counter() - self.started) / 60, 1)
        report = {"step": self.step, "train_loss": loss, "scenes": len(self.eval_renders), "minutes": minutes,
                  **vision_report(self.model, self.tokenizer, self.config.backbone, self.eval_renders,
                                  self.seeing_head, answers=not self.seeing_only)}
        self.history.append(report)
        if report.get("where_mm_mean", math.inf) < self.best[0]:
            self.best = (report["where_mm_mean"], self.step)
            self.save(self.config.output_dir / "best")
        self.save(self.config.output_dir / "last", {"optimizer": self.optimizer.state_dict(),
                                                    "torch_rng": torch.get_rng_state()})
        progress = {"step": self.step, "history": self.history, "best_where_mm": self.best[0],
                    "best_step": self.best[1], "numpy_rng": self.rng.bit_generator.state}
        (self.config.output_dir / PROGRESS_FILE).write_text(json.dumps(progress, indent=2))
        return report

    def save(self, folder: Path, training_state: dict | None = None) -> None:
        """A complete backbone folder (weights, config, tokenizer, processor), replaced only once written."""
        from safetensors.torch import save_model

        from course_lib.vla.seeing import HEAD_FILE

        partial = folder.with_name(folder.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        shutil.copytree(self.config.output_dir / "backbone", partial)
        self.model.save_pretrained(partial, safe_serialization=True)
        (partial / STAGE_FILE).write_text(json.dumps({**self.config.to_json(), "step": self.step}, indent=2))
        if training_state is not None:
            torch.save(training_state, partial / STATE_FILE)
            save_model(self.seeing_head, partial / HEAD_FILE)
        shutil.rmtree(folder, ignore_errors=True)
        partial.rename(folder)


def train_smolvlm(config: SmolVLMStageConfig, progress: bool = True) -> dict:
    """Train, measure on unseen scenes every ``eval_every`` steps, resume from ``last/``; the progress dict."""
    from course_lib.vla.stage_loop import drive_stage

    start = time.perf_counter()
    run = SmolVLMRun(config)
    stop_reason, step_ms = drive_stage(run, config, "SmolVLM stage", progress, start)
    return {"stop_reason": stop_reason, "step": run.step, "best_step": run.best[1], "best_where_mm": run.best[0],
            "wall_s": time.perf_counter() - start, "step_ms": step_ms}


def ship_backbone(stage_dir: Path, target: Path = SHIPPED_BACKBONE) -> Path:
    """Put a stage run's best weights into the backbone folder SmolVLA loads (``data/smolvlm_tiny``), with how
    they were made (``vlm_stage.json``: the settings, the seed and every measurement) and a README."""
    best = Path(stage_dir) / "best"
    if not (best / "model.safetensors").is_file():
        raise FileNotFoundError(f"no trained SmolVLM at {best}: run `python -m course_lib.smolvla.vlm "
                                f"--output-dir {stage_dir}` first.")
    settings = json.loads((best / STAGE_FILE).read_text())
    build_backbone(target, BackboneConfig(**settings["backbone"]))  # the config and tokenizer the run had
    shutil.copy2(best / "model.safetensors", target / "model.safetensors")
    history = json.loads((Path(stage_dir) / PROGRESS_FILE).read_text())["history"]
    settings.update(output_dir="<workspace>/checkpoints/" + Path(stage_dir).name, history=history)
    (target / STAGE_FILE).write_text(json.dumps(settings, indent=2) + "\n")
    (target / "README.md").write_text(backbone_readme(settings))
    return target


def backbone_readme(settings: dict) -> str:
    """How the shipped SmolVLM weights were made, and how well they locate cubes on unseen scenes."""
    last = settings["history"][-1]
    def answers(h: dict) -> str:
        return f"{h['where_mm_mean']:.0f} | {h['where_mm_green']:.0f} |" if "where_mm_mean" in h else "– | – |"

    rows = "\n".join(f"| {h['step']} | {h['seeing_mm_mean']:.0f} | {answers(h)}" for h in settings["history"])
    sizes = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in settings["backbone"].items()
                     if k in ("image_size", "patch_size", "vision_hidden", "vision_layers"))
    return f"""# The course's tiny SmolVLM, after its VLM stage

Config, tokenizer and processor of a toy-sized SmolVLM (`course_lib.smolvla.backbone`), and since the VLM stage
its weights (`model.safetensors`): trained by `course_lib.smolvla.vlm` on the simulator's labelled renders, first
to point at every cube and at the gripper ({settings['tower_steps']} steps), then to answer "where is the <colour>
cube?" ({settings['steps'] - settings['tower_steps']} more steps), batch {settings['batch_size']}, seed
{settings['seed']}. SmolVLA loads it with `--policy.load_vlm_weights=true`; `vlm_stage.json` holds every setting
and measurement. Rebuild it (about {last['minutes']:.0f} minutes on one CPU core):

    python -m course_lib.smolvla.vlm --output-dir workspace/checkpoints/smolvlm_vlm {sizes} \\
        --steps {settings['steps']} --tower-steps {settings['tower_steps']} \\
        --scene-passes {settings['scene_passes']} --seed {settings['seed']}
    python -m course_lib.smolvla.vlm --output-dir workspace/checkpoints/smolvlm_vlm --ship

Measured on {last['scenes']} rendered scenes no training shard holds (mean distance to the truth, mm): the seeing
head reads the connector's image tokens, the very tokens SmolVLA's action expert attends to; the answers are
the language model's own greedy answers, a missed one scored as pointing at the middle of the table.

| step | seeing head (all cubes + gripper) | "where is the … cube?" | green |
|---|---|---|---|
{rows}
"""


def _main(argv: list[str]) -> int:
    parser = cli.parser("Train the course's tiny SmolVLM as an image-text model on labelled simulator renders.",
                        prog="python -m course_lib.smolvla.vlm")
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--render-cache", type=Path)
    parser.add_argument("--ship", action="store_true", help=f"copy the run's best weights into {SHIPPED_BACKBONE}")
    positive = cli.at_least(1)
    for name in ("image-size", "patch-size", "vision-hidden", "vision-layers"):
        parser.add_argument(f"--{name}", type=positive, help="backbone size (default: the shipped backbone's)")
    for name, kind in (("steps", positive), ("tower-steps", cli.at_least(0)), ("batch-size", positive), ("lr", float),
                       ("seeing-weight", float), ("scene-passes", positive), ("eval-every", positive),
                       ("eval-scenes", positive),
                       ("max-minutes", float), ("seed", int), ("threads", positive)):
        parser.add_argument(f"--{name}", type=kind)
    args = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None and k != "traceback"}
    if args.pop("ship"):
        print(f"shipped={ship_backbone(args['output_dir'])}")
        return 0
    sizes = {k: args.pop(k) for k in ("image_size", "patch_size", "vision_hidden", "vision_layers") if k in args}
    result = train_smolvlm(SmolVLMStageConfig(backbone=BackboneConfig(**sizes), **args))
    print(" ".join(f"{k}={v}" for k, v in result.items()))
    return 0 if result["stop_reason"] != "nan_loss" else 1


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
