"""Issue 24 probe: can a ResNet tower learn to *localise* from scratch on a CPU when the simulator's labels
supervise it directly (the seeing head: spatial softmax over the tokens, per colour and the gripper)?

No language model, no actions: tower -> 1x1 projection -> SeeingHead, L1 on table positions, fresh renders
every step (a new 1000-scene shard every 1000/batch*passes steps). Measures mean error (mm) on 300 fresh
scenes and 300 fresh home-pose scenes every --eval-every steps. One json row per evaluation.
usage: tower_first.py NAME --channels 32,64,128,256 --size 96x128 --stride 32 --steps 2000
"""
import argparse
import json
import time
from dataclasses import replace

import numpy as np
import timm
import torch

import course_lib.vla.towers  # noqa: F401  registers course_coord_resnet18
from course_lib.vla.renders import FRESH_SEED, TRAIN_SEED, RenderSettings, render_scenes
from course_lib.vla.seeing import TARGETS, SeeingHead, normalised_targets, to_metres

parser = argparse.ArgumentParser()
parser.add_argument("name")
parser.add_argument("--channels", default="32,64,128,256")
parser.add_argument("--size", default="96x128")
parser.add_argument("--stride", type=int, default=32)
parser.add_argument("--steps", type=int, default=2000)
parser.add_argument("--batch", type=int, default=32)
parser.add_argument("--passes", type=int, default=2)
parser.add_argument("--lr", type=float, default=1e-3)
parser.add_argument("--eval-every", type=int, default=250)
parser.add_argument("--out", default="workspace/results/tower_first.jsonl")
parser.add_argument("--save", default=None)
args = parser.parse_args()
torch.manual_seed(0)
torch.set_num_threads(1)
height, width = (int(v) for v in args.size.split("x"))
channels = tuple(int(c) for c in args.channels.split(","))

tower = timm.create_model("course_coord_resnet18", num_classes=0, global_pool="", channels=channels,
                          output_stride=args.stride)
projector = torch.nn.Conv2d(channels[-1], 128, 1)
head = SeeingHead(128)
parameters = [*tower.parameters(), *projector.parameters(), *head.parameters()]
optimiser = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=1e-4)
schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=args.lr, total_steps=args.steps, pct_start=0.05)
settings = RenderSettings()
fresh = render_scenes(FRESH_SEED, 300, settings, progress=False)
home = render_scenes(FRESH_SEED + 500_000, 300, replace(settings, home_pose_rate=1.0), progress=False)
MEAN = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
STD = torch.tensor([0.229, 0.224, 0.225])[:, None, None]


def pixels(images: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255
    if x.shape[-2:] != (height, width):
        x = torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return (x - MEAN) / STD


def positions(images: np.ndarray) -> torch.Tensor:
    tokens = projector(tower.forward_features(pixels(images))).flatten(2).transpose(1, 2)
    return head(tokens)


def errors_mm(renders) -> dict:
    tower.eval()
    with torch.no_grad():
        guess = np.concatenate([to_metres(positions(renders.images[i:i + 100])) for i in range(0, len(renders), 100)])
    tower.train()
    truth = to_metres(normalised_targets(renders, np.arange(len(renders))))
    error = np.linalg.norm(guess - truth, axis=-1) * 1000  # (N, K)
    cubes = error[:, :-1][np.isfinite(error[:, :-1])]
    return {"cube_mm_mean": round(float(cubes.mean()), 1), "cube_mm_median": round(float(np.median(cubes)), 1),
            "cube_mm_p90": round(float(np.percentile(cubes, 90)), 1),
            "gripper_mm": round(float(np.nanmean(error[:, -1])), 1),
            **{f"{c}_mm": round(float(np.nanmean(error[:, k])), 1) for k, c in enumerate(TARGETS[:-1])}}


shard_steps = max(1, 1000 * args.passes // args.batch)
rng = np.random.default_rng(0)
start = time.time()
for step in range(args.steps):
    if step % shard_steps == 0:
        shard = render_scenes(TRAIN_SEED + 7_000_000 + step // shard_steps * 1000, 1000, settings, progress=False)
        targets = normalised_targets(shard, np.arange(len(shard)))
    pick = rng.choice(len(shard), args.batch, replace=False)
    present = torch.isfinite(targets[pick][..., 0])
    error = (positions(shard.images[pick]) - torch.nan_to_num(targets[pick])).abs().sum(-1)
    loss = (error * present).sum() / present.sum().clamp(min=1)
    optimiser.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(parameters, 1.0)
    optimiser.step()
    schedule.step()
    if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
        row = {"name": args.name, "step": step + 1, "channels": channels, "size": args.size, "stride": args.stride,
               "batch": args.batch, "loss": round(loss.item(), 4), "wall_s": round(time.time() - start, 1),
               "fresh": errors_mm(fresh), "fresh_home": errors_mm(home)}
        print(json.dumps(row), flush=True)
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
if args.save:
    torch.save({"tower": tower.state_dict(), "projector": projector.state_dict(), "head": head.state_dict()}, args.save)
